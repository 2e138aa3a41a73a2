"""The shipped weights on the two real RealSense tabletop frames (test material, never trained on).

The issue's target: every top-1 grasp sits on the object, not on the table plane. The table is the frame's
dominant plane (RANSAC, :func:`aegdn_core.grasp_checks.support_plane`); a grasp is on the object when the
scene around its centre stands well above it. (The depth-only blob grasp, measured the same way, puts its
top grasp on the table's nearest edge in both frames: weights/README.md.)
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from aegdn_core.calibration import shipped_quality_threshold
from aegdn_core.camera import CameraIntrinsics
from aegdn_core.grasp_checks import support_plane
from aegdn_core.pipeline import DetectorConfig
from aegdn_core.postprocess import PostprocessConfig
from aegdn_core.predictors import make_predictor

TABLETOP = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real" / "tabletop"
ON_OBJECT_M = 0.02
"""The top of the scene within a grasp's centre window stands this far above the table on an object (the
mug is 9 cm tall, the box 20 cm; the frames' depth noise on the table is a few millimetres)."""
CENTRE_WINDOW_PX = 5


def _frame(name: str) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    path = TABLETOP / f"{name}.npy"
    if not path.is_file():
        pytest.skip(f"the real tabletop frames are not at {TABLETOP} (../shared is absent)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # pickled by an old NumPy
        frame = np.load(path, allow_pickle=True, encoding="latin1").item()
    depth = frame["depth"].astype(np.float32)
    intrinsics = CameraIntrinsics.from_k(np.asarray(frame["intrinsics_matrix"]).ravel(), depth.shape[1], depth.shape[0])
    return frame["image"], depth, intrinsics


def _top1_height_above_table_m(predictor: str, name: str) -> float | None:
    rgb, depth, intrinsics = _frame(name)
    config = DetectorConfig(postprocess=PostprocessConfig(quality_threshold=shipped_quality_threshold()))
    detection = make_predictor(predictor, None, config=config).detect(rgb, depth, intrinsics)
    if not detection.valid:
        return None
    plane = support_plane(depth, intrinsics)
    assert plane is not None, "no table found in a real tabletop frame"
    heights = plane.height_map(depth, intrinsics)
    rectangle = detection.valid[0].image.rectangle
    x, y, r = round(rectangle.center_x), round(rectangle.center_y), CENTRE_WINDOW_PX
    return float(np.nanmax(heights[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]))


@pytest.mark.parametrize("name", ["blue_mug", "cheezit"])
def test_the_shipped_weights_top_grasp_on_a_real_frame_is_on_the_object_not_the_table(name: str) -> None:
    height_m = _top1_height_above_table_m("aegdn", name)
    assert height_m is not None, "no grasp above the calibrated threshold on a real frame with an object"
    assert height_m > ON_OBJECT_M, f"the top grasp stands {height_m * 1000:.0f} mm above the table"

