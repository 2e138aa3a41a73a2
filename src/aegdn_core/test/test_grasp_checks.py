"""Tests of aegdn_core.grasp_checks: the support plane, pad collisions and support of a grasp in a depth image."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aegdn_core import grasp_checks
from aegdn_core.camera import CameraIntrinsics, robust_depth_m
from aegdn_core.errors import InputError
from aegdn_core.grasp import DetectedGrasp, GraspRectangle, rectangle_corners
from aegdn_core.grasp_checks import (
    GraspCheckConfig,
    GripperGeometry,
    apply_grasp_checks,
    check_grasp,
    grasp_footprint,
    support_plane,
)

INTRINSICS = CameraIntrinsics(fx=433.0, fy=433.0, cx=319.5, cy=239.5, width=640, height=480)
CAMERA_ABOVE_TABLE_M = 0.5
CENTRE_XY = (320.0, 240.0)
BOX_HEIGHT_M = 0.04
NEIGHBOUR_HEIGHT_M = 0.08
GRASP_OPENING_M = 0.06
QUALITY = 0.8


def table_normal(tilt_deg: float) -> np.ndarray:
    """Unit normal of the table, pointing at the camera, tilted about the camera's x axis."""
    tilt = math.radians(tilt_deg)
    return np.array([0.0, math.sin(tilt), -math.cos(tilt)])


def depth_of_heights(heights_m: np.ndarray, tilt_deg: float) -> np.ndarray:
    """The depth image of a scene whose pixel heights above the table are ``heights_m``.

    A point at height h above the plane n · p + d = 0 satisfies n · (z r) + d = h, with r the pixel's ray.
    """
    rows, columns = np.indices(heights_m.shape, dtype=np.float64)
    normal = table_normal(tilt_deg)
    ray_dot_normal = (
        normal[0] * (columns - INTRINSICS.cx) / INTRINSICS.fx
        + normal[1] * (rows - INTRINSICS.cy) / INTRINSICS.fy
        + normal[2]
    )
    return (heights_m - CAMERA_ABOVE_TABLE_M) / ray_dot_normal


def metres_to_px(length_m: float, height_m: float = BOX_HEIGHT_M) -> float:
    """Pixels spanned by ``length_m`` at ``height_m`` above an untilted table."""
    return length_m * INTRINSICS.fx / (CAMERA_ABOVE_TABLE_M - height_m)


def box_heights(
    heights: np.ndarray, x_from_centre_m: tuple[float, float], half_y_m: float, height_m: float
) -> np.ndarray:
    """Raise a box spanning ``x_from_centre_m`` along image x (metres from the grasp centre) to ``height_m``."""
    x0 = round(CENTRE_XY[0] + metres_to_px(x_from_centre_m[0]))
    x1 = round(CENTRE_XY[0] + metres_to_px(x_from_centre_m[1]))
    half_y = round(metres_to_px(half_y_m))
    heights[round(CENTRE_XY[1]) - half_y : round(CENTRE_XY[1]) + half_y + 1, x0 : x1 + 1] = height_m
    return heights


def scene(tilt_deg: float = 0.0, neighbour: bool = False) -> np.ndarray:
    """A 4 cm wide, 4 cm tall box at the image centre; optionally an 8 cm box 3 to 9 cm to its right."""
    heights = np.zeros((INTRINSICS.height, INTRINSICS.width))
    box_heights(heights, (-0.02, 0.02), 0.05, BOX_HEIGHT_M)
    if neighbour:
        box_heights(heights, (0.03, 0.09), 0.05, NEIGHBOUR_HEIGHT_M)
    return depth_of_heights(heights, tilt_deg)


def grasp_across_box(depth: np.ndarray, x: float = CENTRE_XY[0], y: float = CENTRE_XY[1]) -> DetectedGrasp:
    """A grasp closing along image x with a 6 cm opening at the depth seen at ``(x, y)``."""
    z = robust_depth_m(depth, x, y)
    return DetectedGrasp(GraspRectangle(x, y, 0.0, GRASP_OPENING_M * INTRINSICS.fx / z, 40.0), QUALITY)


def checked_one(depth: np.ndarray, grasp: DetectedGrasp, config: GraspCheckConfig) -> grasp_checks.CheckedGrasp:
    (result,) = apply_grasp_checks([grasp], depth, INTRINSICS, config)
    return result


REJECT_ALL = GraspCheckConfig(collision="reject", require_support=True)


def test_plane_fit_recovers_a_tilted_table_and_is_deterministic() -> None:
    depth = scene(tilt_deg=10.0, neighbour=True)
    depth = depth + np.random.default_rng(7).normal(0.0, 0.001, depth.shape)  # 1 mm sensor noise
    first = support_plane(depth, INTRINSICS)
    second = support_plane(depth, INTRINSICS)
    assert first is not None
    assert second is not None
    angle_deg = math.degrees(math.acos(min(1.0, float(first.normal @ table_normal(10.0)))))
    assert angle_deg < 1.0
    assert first.offset_m == pytest.approx(CAMERA_ABOVE_TABLE_M, abs=0.003)
    # The boxes are not table: well under all sampled points lie on the plane.
    assert 0.5 < first.inlier_fraction < 0.99
    assert np.array_equal(first.normal, second.normal)
    assert first.offset_m == second.offset_m


def test_height_map_is_height_above_the_tilted_table_and_nan_where_depth_is_invalid() -> None:
    depth = scene(tilt_deg=10.0)
    depth[0:10, 0:10] = np.nan
    depth[0:10, 10:20] = 0.0
    plane = support_plane(depth, INTRINSICS)
    assert plane is not None
    heights = plane.height_map(depth, INTRINSICS)
    assert heights.shape == depth.shape
    assert np.isnan(heights[0:10, 0:20]).all()
    assert heights[round(CENTRE_XY[1]), round(CENTRE_XY[0])] == pytest.approx(BOX_HEIGHT_M, abs=1e-6)
    assert heights[400, 100] == pytest.approx(0.0, abs=1e-6)


def test_no_plane_without_enough_valid_depth() -> None:
    depth = np.full((INTRINSICS.height, INTRINSICS.width), np.nan)
    depth[:8, :8] = 0.5
    assert support_plane(depth, INTRINSICS) is None


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0])
def test_grasp_across_a_lone_box_passes(tilt_deg: float) -> None:
    depth = scene(tilt_deg)
    result = checked_one(depth, grasp_across_box(depth), REJECT_ALL)
    assert not result.rejected
    assert result.reason == ""
    assert result.grasp.quality == QUALITY
    assert result.verdict is not None
    assert not result.verdict.collides
    assert result.verdict.colliding_fraction == 0.0
    assert result.verdict.supported
    # The box fills 4 of the 7 cm the gripper opens to.
    assert result.verdict.support_fraction == pytest.approx(4 / 7, abs=0.05)


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0])
def test_taller_neighbour_under_a_pad_rejects_the_grasp(tilt_deg: float) -> None:
    depth = scene(tilt_deg, neighbour=True)
    result = checked_one(depth, grasp_across_box(depth), REJECT_ALL)
    assert result.rejected
    assert result.verdict is not None
    assert result.verdict.collides
    assert result.verdict.colliding_fraction == pytest.approx(1.0)
    # Fingertips close 2 cm below the 4 cm top; the neighbour is 8 cm tall.
    assert "finger pad" in result.reason
    assert "6.0 cm taller than the fingertips" in result.reason
    assert result.verdict.supported


def test_grasp_on_empty_table_is_unsupported_and_rejected_when_support_is_required() -> None:
    depth = scene()
    result = checked_one(depth, grasp_across_box(depth, x=120.0, y=100.0), REJECT_ALL)
    assert result.verdict is not None
    assert not result.verdict.supported
    assert result.verdict.support_fraction == 0.0
    assert not result.verdict.collides
    assert result.rejected
    assert result.reason.startswith("nothing stands between the fingers (0 %")


def test_unsupported_grasp_is_kept_when_support_is_not_required() -> None:
    depth = scene()
    result = checked_one(depth, grasp_across_box(depth, x=120.0, y=100.0), GraspCheckConfig(collision="reject"))
    assert not result.rejected
    assert result.reason == ""


def test_downweight_mode_halves_the_quality_and_keeps_the_grasp() -> None:
    depth = scene(neighbour=True)
    result = checked_one(depth, grasp_across_box(depth), GraspCheckConfig(collision="downweight"))
    assert not result.rejected
    assert result.grasp.quality == pytest.approx(QUALITY / 2)
    assert "finger pad" in result.reason


def test_off_mode_returns_the_grasps_untouched_without_fitting_a_plane(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_fitting(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("support_plane must not run when the checks are off")

    monkeypatch.setattr(grasp_checks, "support_plane", no_fitting)
    depth = scene(neighbour=True)
    grasps = [grasp_across_box(depth), grasp_across_box(depth, x=120.0, y=100.0)]
    config = GraspCheckConfig()
    assert not config.active
    results = apply_grasp_checks(grasps, depth, INTRINSICS, config)
    assert [r.grasp for r in results] == grasps
    assert all(r.grasp is g for r, g in zip(results, grasps, strict=True))
    assert not any(r.rejected or r.reason or r.verdict for r in results)


def test_active_means_some_check_is_on() -> None:
    assert GraspCheckConfig(collision="downweight").active
    assert GraspCheckConfig(require_support=True).active


def test_invalid_depth_under_a_pad_is_not_a_collision() -> None:
    depth = scene(neighbour=True)
    neighbour = depth < CAMERA_ABOVE_TABLE_M - NEIGHBOUR_HEIGHT_M + 0.01
    columns = np.indices(depth.shape)[1]
    # Both ways a sensor marks missing depth: NaN and zero.
    depth[neighbour & (columns % 2 == 0)] = np.nan
    depth[neighbour & (columns % 2 == 1)] = 0.0
    result = checked_one(depth, grasp_across_box(depth), REJECT_ALL)
    assert result.verdict is not None
    assert not result.verdict.collides
    assert result.verdict.colliding_fraction == 0.0
    assert not result.rejected


def test_a_frame_of_several_grasps_is_checked_in_order_with_given_centre_depths() -> None:
    depth = scene(neighbour=True)
    grasps = [grasp_across_box(depth), grasp_across_box(depth, x=120.0, y=100.0)]
    centre_depths = [robust_depth_m(depth, g.rectangle.center_x, g.rectangle.center_y) for g in grasps]
    given = apply_grasp_checks(grasps, depth, INTRINSICS, REJECT_ALL, centre_depths_m=centre_depths)
    read_here = apply_grasp_checks(grasps, depth, INTRINSICS, REJECT_ALL)
    assert [r.rejected for r in given] == [True, True]
    assert "finger pad" in given[0].reason
    assert "nothing stands between the fingers" in given[1].reason
    assert [r.reason for r in read_here] == [r.reason for r in given]
    with pytest.raises(InputError, match="2 grasps"):
        apply_grasp_checks(grasps, depth, INTRINSICS, REJECT_ALL, centre_depths_m=centre_depths[:1])


def test_pad_footprints_sit_outside_the_jaw_edges_of_rectangle_corners() -> None:
    gripper = GripperGeometry()
    grasp = DetectedGrasp(GraspRectangle(300.0, 200.0, math.radians(30.0), 50.0, 30.0), QUALITY)
    depth_m = 0.45
    footprint = grasp_footprint(grasp, depth_m, INTRINSICS, gripper)
    px_per_m = INTRINSICS.fx / depth_m
    expected_opening_m = min(gripper.max_opening_m, 50.0 / px_per_m + gripper.opening_margin_m)
    assert footprint.commanded_opening_m == pytest.approx(expected_opening_m)
    commanded = GraspRectangle(300.0, 200.0, math.radians(30.0), expected_opening_m * px_per_m, 30.0)
    corners = rectangle_corners(commanded)
    centre = np.array([300.0, 200.0])
    thickness_px = gripper.pad_thickness_m * px_per_m
    # Jaw edges are 3→0 (−axis side) and 1→2 (+axis side); each pad sits just beyond its edge.
    for pad, jaw_edge in zip(footprint.pads, ((3, 0), (1, 2)), strict=True):
        edge_middle = corners[list(jaw_edge)].mean(axis=0)
        outward = (edge_middle - centre) / np.linalg.norm(edge_middle - centre)
        np.testing.assert_allclose(pad.mean(axis=0), edge_middle + outward * thickness_px / 2, atol=1e-9)
        sides = sorted(float(np.linalg.norm(pad[i] - pad[i - 1])) for i in range(4))
        np.testing.assert_allclose(sides, [thickness_px] * 2 + [gripper.pad_width_m * px_per_m] * 2)


@pytest.mark.parametrize(("mirrored", "collides"), [(False, True), (True, False)])
def test_collisions_are_looked_for_where_the_pads_are_on_screen(mirrored: bool, collides: bool) -> None:
    """A tall post just beyond rectangle_corners' jaw edge 1→2 collides; mirrored top-to-bottom it does not."""
    grasp = DetectedGrasp(GraspRectangle(300.0, 200.0, math.radians(30.0), 50.0, 30.0), QUALITY)
    depth_m = 0.45
    gripper = GripperGeometry()
    commanded_px = grasp_footprint(grasp, depth_m, INTRINSICS, gripper).commanded_opening_m * INTRINSICS.fx / depth_m
    corners = rectangle_corners(GraspRectangle(300.0, 200.0, math.radians(30.0), commanded_px, 30.0))
    jaw_edge_middle = corners[[1, 2]].mean(axis=0)
    outward = (jaw_edge_middle - [300.0, 200.0]) / np.linalg.norm(jaw_edge_middle - [300.0, 200.0])
    post_x, post_y = jaw_edge_middle + outward * gripper.pad_thickness_m * INTRINSICS.fx / depth_m / 2
    heights = np.zeros((INTRINSICS.height, INTRINSICS.width))
    heights[195:206, 295:306] = BOX_HEIGHT_M
    if mirrored:
        post_y = 2 * 200.0 - post_y
    heights[round(post_y) - 3 : round(post_y) + 4, round(post_x) - 3 : round(post_x) + 4] = 0.1
    verdict = check_grasp(grasp, heights, INTRINSICS, depth_m, GraspCheckConfig(collision="reject"))
    assert verdict.collides is collides


@pytest.mark.parametrize(
    ("values", "field_name"),
    [
        ({"collision": "maybe"}, "collision"),
        ({"downweight_factor": 1.0}, "downweight_factor"),
        ({"downweight_factor": 0.0}, "downweight_factor"),
        ({"min_support_fraction": 1.5}, "min_support_fraction"),
        ({"max_colliding_fraction": -0.1}, "max_colliding_fraction"),
        ({"max_colliding_fraction": math.nan}, "max_colliding_fraction"),
        ({"clearance_m": -0.001}, "clearance_m"),
        ({"min_object_height_m": math.inf}, "min_object_height_m"),
    ],
)
def test_bad_check_config_names_the_field(values: dict[str, object], field_name: str) -> None:
    with pytest.raises(InputError, match=rf"GraspCheckConfig\.{field_name} must be"):
        GraspCheckConfig(**values)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("values", "field_name"),
    [
        ({"pad_width_m": 0.0}, "pad_width_m"),
        ({"pad_thickness_m": math.nan}, "pad_thickness_m"),
        ({"max_opening_m": math.inf}, "max_opening_m"),
        ({"opening_margin_m": -0.01}, "opening_margin_m"),
        ({"grasp_depth_offset_m": -0.02}, "grasp_depth_offset_m"),
    ],
)
def test_bad_gripper_geometry_names_the_field(values: dict[str, float], field_name: str) -> None:
    with pytest.raises(InputError, match=rf"GripperGeometry\.{field_name} must be"):
        GripperGeometry(**values)
