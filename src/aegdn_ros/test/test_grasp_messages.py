"""Detection → GraspArray, PoseStamped and gripper markers, without a ROS graph."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from aegdn_core.camera import CameraIntrinsics, grasp_pose_in_camera, matrix_from_xyz_quat, transform_grasp
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.pipeline import Detection, GraspCandidate
from aegdn_core.preprocess import CropResize
from aegdn_ros.conversions import pose_to_matrix
from aegdn_ros.errors import ConversionError
from aegdn_ros.grasp_messages import (
    FINGER_LENGTH_M,
    STEM_LENGTH_M,
    best_grasp_pose,
    candidate_to_grasp,
    detection_to_grasp_array,
    grasp_markers,
    gripper_points,
)

INTRINSICS = CameraIntrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
T_BASE_CAMERA = matrix_from_xyz_quat([0.4, 0.0, 0.6, 1.0, 0.0, 0.0, 0.0])  # looking straight down
HEADER = Header(stamp=Time(sec=12, nanosec=345), frame_id="base_link")


def _candidate(x: float, y: float, angle: float, quality: float, depth_m: float = 0.5) -> GraspCandidate:
    grasp = DetectedGrasp(GraspRectangle(x, y, angle, opening_px=60.0, jaw_px=30.0), quality)
    in_camera = grasp_pose_in_camera(grasp, depth_m, INTRINSICS, frame="camera")
    return GraspCandidate(grasp, depth_m, in_camera, transform_grasp(T_BASE_CAMERA, in_camera, "base_link"))


def _rejected(x: float, y: float, quality: float) -> GraspCandidate:
    grasp = DetectedGrasp(GraspRectangle(x, y, 0.0, 40.0, 20.0), quality)
    return GraspCandidate(grasp, math.nan, None, None, f"no valid depth within 5 px of pixel ({x:.0f}, {y:.0f})")


def _detection(*candidates: GraspCandidate) -> Detection:
    return Detection(
        candidates=candidates,
        quality_map=np.zeros((300, 300), np.float32),
        crop=CropResize(80, 0, 480),
        preprocess_s=0.0,
        inference_s=0.0,
        postprocess_s=0.0,
    )


def test_a_grasp_message_carries_pose_sizes_quality_and_image_geometry() -> None:
    candidate = _candidate(400.0, 200.0, 0.3, quality=0.8)
    msg = candidate_to_grasp(candidate)
    np.testing.assert_allclose(pose_to_matrix(msg.pose), candidate.in_base.T_frame_grasp, atol=1e-9)
    assert msg.opening_width_m == pytest.approx(60.0 * 0.5 / 500.0)
    assert msg.jaw_size_m == pytest.approx(30.0 * 0.5 / 500.0)
    assert msg.quality == pytest.approx(0.8)
    assert (msg.center_x_px, msg.center_y_px) == (400.0, 200.0)
    assert msg.angle_rad == pytest.approx(0.3)
    assert (msg.opening_width_px, msg.jaw_size_px) == (60.0, 30.0)


def test_a_candidate_without_a_pose_cannot_become_a_message() -> None:
    with pytest.raises(ConversionError, match=r"grasp at pixel \(10.0, 20.0\) has no base-frame pose: no valid depth"):
        candidate_to_grasp(_rejected(10.0, 20.0, 0.5))


def test_the_array_keeps_the_detectors_order_and_skips_grasps_without_depth() -> None:
    detection = _detection(_candidate(300, 200, 0.0, 0.9), _rejected(10, 10, 0.7), _candidate(350, 260, 1.0, 0.4))
    grasps = detection_to_grasp_array(detection, HEADER)
    assert [round(g.quality, 3) for g in grasps.grasps] == [0.9, 0.4]
    assert grasps.header.frame_id == "base_link"
    assert (grasps.header.stamp.sec, grasps.header.stamp.nanosec) == (12, 345)


def test_poses_in_another_frame_than_the_header_are_refused() -> None:
    detection = _detection(_candidate(300, 200, 0.0, 0.9))
    with pytest.raises(ConversionError, match=r"grasp poses are in frames \['base_link'\] but the header says 'world'"):
        detection_to_grasp_array(detection, Header(frame_id="world"))


def test_the_best_pose_is_the_first_grasp_under_the_arrays_header() -> None:
    detection = _detection(_candidate(300, 200, 0.0, 0.9), _candidate(200, 100, 0.5, 0.3))
    grasps = detection_to_grasp_array(detection, HEADER)
    best = best_grasp_pose(grasps)
    assert best is not None
    assert best.header.frame_id == "base_link"
    assert best.header.stamp.sec == 12
    assert best.pose == grasps.grasps[0].pose


def test_an_empty_array_has_no_best_pose() -> None:
    assert best_grasp_pose(detection_to_grasp_array(_detection(), HEADER)) is None


def test_the_best_pose_approaches_along_the_optical_axis_and_closes_along_the_image_axis() -> None:
    angle = 0.4
    grasps = detection_to_grasp_array(_detection(_candidate(320, 240, angle, 0.9)), HEADER)
    T = pose_to_matrix(best_grasp_pose(grasps).pose)
    np.testing.assert_allclose(T[:3, 2], T_BASE_CAMERA[:3, 2], atol=1e-9)  # z: straight down
    closing_in_camera = np.array([math.cos(angle), -math.sin(angle), 0.0])
    np.testing.assert_allclose(T[:3, 1], T_BASE_CAMERA[:3, :3] @ closing_in_camera, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [0.4, 0.0, 0.1], atol=1e-9)  # principal point at 0.5 m


def test_markers_start_with_a_delete_all_then_one_gripper_per_grasp() -> None:
    detection = _detection(_candidate(300, 200, 0.0, 0.9), _candidate(200, 100, 0.5, 0.1))
    grasps = detection_to_grasp_array(detection, HEADER)
    markers = grasp_markers(grasps).markers
    assert markers[0].action == Marker.DELETEALL
    assert [m.id for m in markers[1:]] == [0, 1]
    for marker, grasp in zip(markers[1:], grasps.grasps, strict=True):
        assert marker.type == Marker.LINE_LIST
        assert marker.header.frame_id == "base_link"
        assert marker.pose == grasp.pose
        assert len(marker.points) % 2 == 0
    assert markers[1].color.g > markers[2].color.g  # better grasps are greener


def test_an_empty_array_still_clears_old_markers() -> None:
    markers = grasp_markers(detection_to_grasp_array(_detection(), HEADER)).markers
    assert [m.action for m in markers] == [Marker.DELETEALL]


def test_the_gripper_fingers_stand_the_opening_apart_and_end_at_grasp_depth() -> None:
    points = np.array([(p.x, p.y, p.z) for p in gripper_points(opening_m=0.06, jaw_m=0.02)])
    fingers = points[:4]
    np.testing.assert_allclose(sorted({round(y, 9) for y in fingers[:, 1]}), [-0.03, 0.03])
    assert fingers[:, 2].max() == 0.0
    assert fingers[:, 2].min() == pytest.approx(-FINGER_LENGTH_M)
    assert points[:, 2].min() == pytest.approx(-FINGER_LENGTH_M - STEM_LENGTH_M)
    assert np.ptp(points[4:8, 0]) == pytest.approx(0.02)  # jaw edges across the fingertips


def test_a_closed_grasp_is_still_drawn_with_two_separate_fingers() -> None:
    points = np.array([(p.x, p.y, p.z) for p in gripper_points(opening_m=0.0, jaw_m=0.0)])
    assert np.ptp(points[:4, 1]) > 0.0
