"""The grasp checks inside the detection pipeline: what every predictor's candidates go through."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.grasp_checks import GraspCheckConfig
from aegdn_core.pipeline import DetectorConfig, GraspPredictor, ImageGrasps
from aegdn_core.preprocess import center_crop

INTRINSICS = CameraIntrinsics(fx=433.0, fy=433.0, cx=319.5, cy=239.5, width=640, height=480)
TABLE_DEPTH_M = 0.5
BOX_TOP_DEPTH_M = 0.46  # a 4 cm box
TALL_TOP_DEPTH_M = 0.40  # a 10 cm box
OPENING_PX = 60.0  # about 6 cm at the box top


def _scene() -> np.ndarray:
    """A 4 cm box at the centre, a 10 cm box beside it on the right, a free 4 cm box on the left."""
    depth = np.full((480, 640), TABLE_DEPTH_M)
    depth[220:260, 300:340] = BOX_TOP_DEPTH_M  # centre box, 40 px wide
    depth[200:280, 352:420] = TALL_TOP_DEPTH_M  # tall neighbour where the centre grasp's right pad lands
    depth[220:260, 100:140] = BOX_TOP_DEPTH_M  # a lone box
    return depth


class _Fixed(GraspPredictor):
    """Returns the same grasps for every frame: the pipeline's own behaviour is under test."""

    def __init__(self, grasps: tuple[DetectedGrasp, ...], config: DetectorConfig) -> None:
        super().__init__(config)
        self._grasps = grasps

    def describe(self) -> str:
        return "fixed grasps"

    def image_grasps(self, rgb, depth_m, intrinsics) -> ImageGrasps:
        crop = center_crop(480, 640, 480, 480)
        return ImageGrasps(self._grasps, np.zeros((480, 480), np.float32), crop, 0.0, 0.0, 0.0)


CROWDED = DetectedGrasp(GraspRectangle(320.0, 240.0, 0.0, OPENING_PX, 20.0), 0.9)
FREE = DetectedGrasp(GraspRectangle(120.0, 240.0, 0.0, OPENING_PX, 20.0), 0.6)
EMPTY_TABLE = DetectedGrasp(GraspRectangle(520.0, 400.0, math.pi / 4, OPENING_PX, 20.0), 0.7)


def _detect(checks: GraspCheckConfig):
    predictor = _Fixed((CROWDED, FREE, EMPTY_TABLE), DetectorConfig(checks=checks))
    return predictor.detect(None, _scene(), INTRINSICS)


def test_with_the_checks_off_every_located_grasp_stays_in_its_order() -> None:
    detection = _detect(GraspCheckConfig())
    assert [c.image for c in detection.valid] == [CROWDED, FREE, EMPTY_TABLE]


def test_a_pad_over_a_taller_neighbour_rejects_the_grasp() -> None:
    detection = _detect(GraspCheckConfig(collision="reject"))
    assert [c.image for c in detection.valid] == [EMPTY_TABLE, FREE], "usable ones, best first"
    (rejected,) = [c for c in detection.candidates if c.in_camera is None]
    assert rejected.image == CROWDED
    assert "finger pad" in rejected.rejection


def test_downweighting_keeps_the_crowded_grasp_behind_the_free_ones() -> None:
    detection = _detect(GraspCheckConfig(collision="downweight", downweight_factor=0.5))
    assert [c.image.rectangle for c in detection.valid] == [EMPTY_TABLE.rectangle, FREE.rectangle, CROWDED.rectangle]
    crowded = next(c for c in detection.valid if c.image.rectangle == CROWDED.rectangle)
    assert crowded.image.quality == 0.45
    assert crowded.in_camera is not None


def test_requiring_support_drops_a_grasp_on_the_bare_table() -> None:
    detection = _detect(dataclasses.replace(GraspCheckConfig(), require_support=True))
    assert EMPTY_TABLE not in [c.image for c in detection.valid]
    assert FREE in [c.image for c in detection.valid]
    (dropped,) = [c for c in detection.candidates if c.image == EMPTY_TABLE]
    assert "nothing stands between the fingers" in dropped.rejection


def test_a_fitted_grasp_is_located_anew_at_its_new_centre_with_its_new_opening() -> None:
    """A narrow grasp right of the lone box's middle (columns 100 to 139, 4 cm tall) is moved onto it."""
    off_centre = DetectedGrasp(GraspRectangle(130.0, 240.0, 0.0, 5.0, 20.0), 0.6)

    def located(checks: GraspCheckConfig):
        (candidate,) = _Fixed((off_centre,), DetectorConfig(checks=checks)).detect(None, _scene(), INTRINSICS).valid
        return candidate

    before, after = located(GraspCheckConfig()), located(GraspCheckConfig(fit_opening=True))
    px_per_m = INTRINSICS.fx / BOX_TOP_DEPTH_M
    assert after.image.rectangle.center_x == pytest.approx(119.5, abs=1.0)
    assert before.in_camera.T_frame_grasp[0, 3] == pytest.approx((130.0 - INTRINSICS.cx) / px_per_m, abs=0.001)
    assert after.in_camera.T_frame_grasp[0, 3] == pytest.approx((119.5 - INTRINSICS.cx) / px_per_m, abs=0.001)
    clearance_m = GraspCheckConfig().fit_clearance_m
    assert after.in_camera.opening_m == pytest.approx(40 / px_per_m + 2 * clearance_m, abs=0.0015)
    assert before.in_camera.opening_m == pytest.approx(5 / px_per_m, abs=0.0005)
