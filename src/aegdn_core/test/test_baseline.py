"""The depth-only blob grasp that calibrates the rectangle metric."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aegdn_core.baseline import BlobGraspConfig, blob_grasp
from aegdn_core.errors import InputError
from aegdn_core.geometry import angle_difference_rad

TABLE_M = 0.5


def _depth_with_box(centre_xy: tuple[int, int], half_sizes_px: tuple[int, int], angle_deg: float) -> np.ndarray:
    """A flat table with one raised box, its long side ``angle_deg`` counter-clockwise from the image x axis."""
    depth = np.full((120, 160), TABLE_M, np.float32)
    ys, xs = np.mgrid[0:120, 0:160].astype(np.float64)
    a = math.radians(angle_deg)
    along = (xs - centre_xy[0]) * math.cos(a) - (ys - centre_xy[1]) * math.sin(a)
    across = (xs - centre_xy[0]) * math.sin(a) + (ys - centre_xy[1]) * math.cos(a)
    inside = (np.abs(along) <= half_sizes_px[0]) & (np.abs(across) <= half_sizes_px[1])
    depth[inside] = TABLE_M - 0.03
    return depth


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, -60.0, 90.0])
def test_it_grasps_a_box_at_its_centre_across_its_short_side(angle_deg: float) -> None:
    grasp = blob_grasp(_depth_with_box((70, 50), (30, 8), angle_deg))
    rect = grasp.rectangle
    assert grasp.quality == 1.0
    assert (rect.center_x, rect.center_y) == pytest.approx((70, 50), abs=0.5)
    # Across the long side: 90 degrees from it.
    assert angle_difference_rad(rect.angle_rad, math.radians(angle_deg + 90.0)) < math.radians(3.0)
    # The short side is 17 px, plus the margin.
    assert rect.opening_px == pytest.approx(17 + BlobGraspConfig().margin_px, abs=1.5)
    assert rect.jaw_px == pytest.approx(rect.opening_px / 2)


def test_the_largest_blob_wins_and_invalid_depth_is_not_an_object() -> None:
    depth = _depth_with_box((110, 60), (20, 10), 0.0)
    depth[10:14, 10:14] = TABLE_M - 0.05  # a small second object
    depth[100:110, 10:40] = np.nan  # holes in the depth are not objects
    depth[0:3, 60:90] = 0.0
    rect = blob_grasp(depth).rectangle
    assert (rect.center_x, rect.center_y) == pytest.approx((110, 60), abs=0.5)


def test_a_scene_without_objects_gives_a_zero_quality_grasp_at_the_image_centre() -> None:
    for depth in (np.full((120, 160), TABLE_M, np.float32), np.full((120, 160), np.nan, np.float32)):
        grasp = blob_grasp(depth)
        assert grasp.quality == 0.0
        assert (grasp.rectangle.center_x, grasp.rectangle.center_y) == (80, 60)


def test_a_bump_lower_than_the_height_threshold_is_support() -> None:
    depth = np.full((120, 160), TABLE_M, np.float32)
    depth[40:60, 40:60] = TABLE_M - 0.004
    assert blob_grasp(depth).quality == 0.0
    assert blob_grasp(depth, BlobGraspConfig(min_height_m=0.003)).quality == 1.0


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(InputError, match=r"depth must be \[H, W\]"):
        blob_grasp(np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="min_height_m"):
        BlobGraspConfig(min_height_m=0.0)
