"""``evaluate_checked``: the rectangle metric on the grasp the detector would act on, after its grasp checks."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.datasets import GraspSample
from aegdn_core.errors import DatasetError
from aegdn_core.evaluation import evaluate_checked, save_prediction_grid
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.grasp_checks import GraspCheckConfig
from aegdn_core.pipeline import DetectorConfig, GraspPredictor, ImageGrasps
from aegdn_core.predictors import BlobPredictor
from aegdn_core.preprocess import center_crop

SIDE_PX = 120
TABLE_M = 0.60
BOX_TOP_M = 0.55
BOX = (slice(50, 70), slice(50, 70))
CAMERA = CameraIntrinsics(fx=600.0, fy=600.0, cx=59.5, cy=59.5, width=SIDE_PX, height=SIDE_PX)
ON_THE_BOX = GraspRectangle(center_x=60.0, center_y=60.0, angle_rad=0.0, opening_px=30.0, jaw_px=10.0)
ON_THE_TABLE = GraspRectangle(center_x=20.0, center_y=20.0, angle_rad=0.0, opening_px=30.0, jaw_px=10.0)
SUPPORT_ONLY = GraspCheckConfig(require_support=True)


class _Scripted(GraspPredictor):
    """Gives the same ranked grasps on every frame, whatever it sees."""

    def __init__(self, grasps: tuple[DetectedGrasp, ...], config: DetectorConfig) -> None:
        super().__init__(config)
        self.grasps = grasps

    def describe(self) -> str:
        return "scripted"

    def image_grasps(
        self, rgb: NDArray[np.uint8] | None, depth_m: NDArray[np.floating], intrinsics: CameraIntrinsics
    ) -> ImageGrasps:
        crop = center_crop(SIDE_PX, SIDE_PX, SIDE_PX, SIDE_PX)
        return ImageGrasps(self.grasps, np.zeros((SIDE_PX, SIDE_PX), np.float32), crop, 0.0, 0.0, 0.0)


class _BoxOnATable:
    """One view of a 5 cm box on a flat table, labelled with the grasp across the box."""

    def __init__(self, camera: CameraIntrinsics | None = CAMERA) -> None:
        self.camera = camera

    def __len__(self) -> int:
        return 1

    @property
    def sample_ids(self) -> tuple[str, ...]:
        return ("box",)

    @property
    def object_ids(self) -> tuple[str, ...]:
        return ("box",)

    def load(self, index: int) -> GraspSample:
        depth = np.full((SIDE_PX, SIDE_PX), TABLE_M, np.float32)
        depth[BOX] = BOX_TOP_M
        rgb = np.full((SIDE_PX, SIDE_PX, 3), 120, np.uint8)
        return GraspSample(rgb, depth, (ON_THE_BOX,), "box", "box", self.camera)


def _scripted(*rectangles_and_qualities: tuple[GraspRectangle, float], checks: GraspCheckConfig) -> _Scripted:
    grasps = tuple(DetectedGrasp(rect, quality) for rect, quality in rectangles_and_qualities)
    return _Scripted(grasps, DetectorConfig(symmetry="none", checks=checks))


def test_the_score_is_of_the_best_grasp_that_survives_the_checks() -> None:
    unchecked = _scripted((ON_THE_TABLE, 0.9), (ON_THE_BOX, 0.5), checks=GraspCheckConfig())
    checked = _scripted((ON_THE_TABLE, 0.9), (ON_THE_BOX, 0.5), checks=SUPPORT_ONLY)
    plain = evaluate_checked(unchecked, _BoxOnATable())
    supported = evaluate_checked(checked, _BoxOnATable())
    assert plain.records[0].prediction is not None
    assert plain.records[0].prediction.rectangle == ON_THE_TABLE
    assert plain.correct == (0, 0, 0)
    assert supported.records[0].prediction is not None
    assert supported.records[0].prediction.rectangle == ON_THE_BOX
    assert supported.correct == (1, 1, 1)


def test_a_sample_where_no_grasp_survives_is_a_miss_and_is_counted(tmp_path: Path) -> None:
    result = evaluate_checked(_scripted((ON_THE_TABLE, 0.9), checks=SUPPORT_ONLY), _BoxOnATable())
    record = result.records[0]
    assert record.prediction is None
    assert record.correct == (False, False, False)
    assert math.isnan(record.opening_ratio)
    assert result.summary()["without_grasp"] == 1
    assert result.summary()["median_opening_ratio"] is None
    sample = _BoxOnATable().load(0)
    grid = save_prediction_grid(tmp_path / "grid.png", [sample], [None], [sample.rectangles], tile_px=64)
    picture = cv2.imread(str(grid))
    assert picture is not None
    assert picture.shape == (64, 64, 3)


def test_the_opening_fit_narrows_a_grasp_to_the_box_and_is_scored_on_it() -> None:
    too_wide = GraspRectangle(center_x=60.0, center_y=60.0, angle_rad=0.0, opening_px=90.0, jaw_px=10.0)
    unfitted = evaluate_checked(_scripted((too_wide, 0.9), checks=GraspCheckConfig()), _BoxOnATable())
    fitted = evaluate_checked(_scripted((too_wide, 0.9), checks=GraspCheckConfig(fit_opening=True)), _BoxOnATable())
    # The 90 px rectangle holds the 30 px label a third of its area: below the 0.35 threshold, above 0.25.
    assert unfitted.correct == (1, 1, 0)
    assert unfitted.records[0].opening_ratio == pytest.approx(3.0)
    assert fitted.correct == (1, 1, 1)
    assert fitted.records[0].prediction is not None
    assert fitted.records[0].prediction.rectangle.opening_px < 40.0


def test_the_blob_baseline_is_scored_by_the_same_rule() -> None:
    result = evaluate_checked(BlobPredictor(DetectorConfig(checks=GraspCheckConfig(fit_opening=True))), _BoxOnATable())
    assert result.records[0].prediction is not None
    assert result.correct == (1, 1, 1)


def test_a_sample_without_a_camera_is_refused_by_name() -> None:
    with pytest.raises(DatasetError, match="sample 'box' has no camera intrinsics"):
        evaluate_checked(_scripted((ON_THE_BOX, 0.9), checks=SUPPORT_ONLY), _BoxOnATable(camera=None))
