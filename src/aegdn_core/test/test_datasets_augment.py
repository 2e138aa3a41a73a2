"""Tests of the rotation-and-zoom augmentation: image content and labels must move together."""

from __future__ import annotations

import math
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pytest

from aegdn_core.datasets import CornellDataset, GraspSample, random_rotate_zoom, rotate_zoom
from aegdn_core.grasp import GraspRectangle, rectangle_corners, rectangle_from_corners, wrap_angle

REAL_CORNELL = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real" / "cornell"
SIZE_PX = 160
# An exact rectangle with integer corners near the image centre: sides (24, -18) and (9, 12).
CORNERS = np.array([(68.0, 77.0), (92.0, 59.0), (101.0, 71.0), (77.0, 89.0)])
DOT_TOLERANCE_PX = 1.5
QUARTER_TURN_RAD = math.pi / 2


def dotted_sample() -> GraspSample:
    """Black image with a bright 3×3 dot at three of the rectangle's corners, one colour channel each."""
    rgb = np.zeros((SIZE_PX, SIZE_PX, 3), np.uint8)
    for channel, (x, y) in enumerate(CORNERS[:3].astype(int)):
        rgb[y - 1 : y + 2, x - 1 : x + 2, channel] = 255
    depth = np.full((SIZE_PX, SIZE_PX), 0.7, np.float32)
    depth[10:20, 30:45] = np.nan
    rect = rectangle_from_corners(CORNERS)
    return GraspSample(rgb, depth, (rect,), "dots", "dots_0")


def dot_centroid(channel_image: np.ndarray) -> np.ndarray:
    weights = channel_image.astype(np.float64)
    rows, cols = np.indices(weights.shape)
    return np.array([(cols * weights).sum(), (rows * weights).sum()]) / weights.sum()


def assert_dots_on_corners(sample: GraspSample) -> None:
    corners = rectangle_corners(sample.rectangles[0])
    matched = set()
    for channel in range(3):
        distances = np.linalg.norm(corners - dot_centroid(sample.rgb[:, :, channel]), axis=1)
        assert distances.min() < DOT_TOLERANCE_PX
        matched.add(int(distances.argmin()))
    assert len(matched) == 3


def test_rectangle_built_from_the_corners_reproduces_them() -> None:
    assert np.allclose(rectangle_corners(dotted_sample().rectangles[0]), CORNERS)


def test_zoom_one_and_no_turn_is_the_identity() -> None:
    sample = dotted_sample()
    same = rotate_zoom(sample, 0.0, 1.0)
    assert np.array_equal(same.rgb, sample.rgb)
    assert np.array_equal(same.depth_m, sample.depth_m, equal_nan=True)
    assert astuple(same.rectangles[0]) == pytest.approx(astuple(sample.rectangles[0]))
    assert (same.object_id, same.sample_id) == (sample.object_id, sample.sample_id)


def test_quarter_turn_moves_pixels_like_numpy_rot90() -> None:
    sample = dotted_sample()
    turned = rotate_zoom(sample, QUARTER_TURN_RAD, 1.0)
    # rot90 turns the array counter-clockwise as displayed, the sense of our angles.
    assert np.array_equal(turned.rgb, np.rot90(sample.rgb))
    assert np.array_equal(turned.depth_m, np.rot90(sample.depth_m), equal_nan=True)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
@pytest.mark.parametrize("zoom", [1.0, 0.8, 0.5])
def test_corners_land_on_the_same_image_content(turns: int, zoom: float) -> None:
    assert_dots_on_corners(rotate_zoom(dotted_sample(), turns * QUARTER_TURN_RAD, zoom))


def test_corners_land_on_the_same_content_for_a_turn_that_is_not_a_quarter() -> None:
    assert_dots_on_corners(rotate_zoom(dotted_sample(), 0.4, 0.7))


@pytest.mark.parametrize("rotation_rad", [QUARTER_TURN_RAD, math.pi, 0.3, -1.1])
def test_angle_changes_by_exactly_the_rotation_and_lengths_by_the_zoom(rotation_rad: float) -> None:
    sample = dotted_sample()
    before = sample.rectangles[0]
    after = rotate_zoom(sample, rotation_rad, 0.5).rectangles[0]
    assert wrap_angle(after.angle_rad - before.angle_rad - rotation_rad) == pytest.approx(0.0, abs=1e-12)
    assert after.opening_px == pytest.approx(2 * before.opening_px)
    assert after.jaw_px == pytest.approx(2 * before.jaw_px)


def test_quarter_turns_keep_unknown_depth_exactly_as_much() -> None:
    sample = dotted_sample()
    for turns in range(4):
        turned = rotate_zoom(sample, turns * QUARTER_TURN_RAD, 1.0)
        assert np.isnan(turned.depth_m).sum() == np.isnan(sample.depth_m).sum()
        assert set(np.unique(turned.depth_m[~np.isnan(turned.depth_m)])) == {np.float32(0.7)}


def test_zooming_in_keeps_depth_values_without_inventing_new_ones() -> None:
    sample = dotted_sample()
    zoomed = rotate_zoom(sample, 0.0, 0.6)
    # A NaN block 10×15 px inside the crop grows by 1/0.6 on each side, with no partial values.
    assert set(np.unique(zoomed.depth_m[~np.isnan(zoomed.depth_m)])) == {np.float32(0.7)}


def test_source_outside_the_input_becomes_black_and_unknown() -> None:
    zoomed_out = rotate_zoom(dotted_sample(), 0.0, 2.0)
    assert np.isnan(zoomed_out.depth_m[0, 0])
    assert zoomed_out.rgb[0, 0].tolist() == [0, 0, 0]
    assert np.isfinite(zoomed_out.depth_m[SIZE_PX // 2, SIZE_PX // 2])


def test_augmentation_does_not_modify_its_input() -> None:
    sample = dotted_sample()
    rgb, depth, rects = sample.rgb.copy(), sample.depth_m.copy(), sample.rectangles
    out = random_rotate_zoom(sample, np.random.default_rng(0))
    assert out is not sample
    assert np.array_equal(sample.rgb, rgb)
    assert np.array_equal(sample.depth_m, depth, equal_nan=True)
    assert sample.rectangles is rects


def test_random_augmentation_turns_by_quarters_and_zooms_within_the_range() -> None:
    rng = np.random.default_rng(11)
    sample = dotted_sample()
    before = sample.rectangles[0]
    seen_turns = set()
    for _ in range(40):
        out = random_rotate_zoom(sample, rng)
        after = out.rectangles[0]
        turn = wrap_angle(after.angle_rad - before.angle_rad)
        assert min(abs(turn), abs(abs(turn) - QUARTER_TURN_RAD)) == pytest.approx(0.0, abs=1e-9)
        seen_turns.add(round(turn / QUARTER_TURN_RAD))
        assert 1.0 <= after.opening_px / before.opening_px <= 2.0
        assert_dots_on_corners(out)
    assert len(seen_turns) == 2


def test_random_augmentation_is_reproducible_from_the_seed() -> None:
    sample = dotted_sample()
    a = random_rotate_zoom(sample, np.random.default_rng(5))
    b = random_rotate_zoom(sample, np.random.default_rng(5))
    assert np.array_equal(a.rgb, b.rgb)
    assert a.rectangles == b.rectangles


def test_free_rotation_draws_angles_that_are_not_quarter_turns() -> None:
    rng = np.random.default_rng(3)
    sample = dotted_sample()
    before = sample.rectangles[0].angle_rad
    turns = [
        wrap_angle(random_rotate_zoom(sample, rng, quarter_turns=False).rectangles[0].angle_rad - before)
        for _ in range(5)
    ]
    assert any(min(abs(t), abs(abs(t) - QUARTER_TURN_RAD)) > 0.01 for t in turns)


def test_non_positive_zoom_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"zoom must be positive, got 0\.0"):
        rotate_zoom(dotted_sample(), 0.0, 0.0)


@pytest.mark.parametrize("zoom_range", [(0.0, 1.0), (0.9, 0.5)])
def test_zoom_range_that_is_not_increasing_and_positive_is_rejected(zoom_range: tuple[float, float]) -> None:
    with pytest.raises(ValueError, match="zoom_range must satisfy 0 < low <= high"):
        random_rotate_zoom(dotted_sample(), np.random.default_rng(0), zoom_range=zoom_range)


def test_real_cornell_half_turn_flips_image_and_rectangle_centres() -> None:
    if not (REAL_CORNELL / "01").is_dir():
        pytest.skip(f"real Cornell samples not found at {REAL_CORNELL}")
    sample = CornellDataset(REAL_CORNELL).load(0)
    height, width = sample.depth_m.shape
    turned = rotate_zoom(sample, math.pi, 1.0)
    assert np.array_equal(turned.rgb, np.rot90(sample.rgb, 2))
    assert np.array_equal(turned.depth_m, np.rot90(sample.depth_m, 2))
    for before, after in zip(sample.rectangles, turned.rectangles, strict=True):
        expected = GraspRectangle(
            width - 1 - before.center_x,
            height - 1 - before.center_y,
            before.angle_rad,
            before.opening_px,
            before.jaw_px,
        )
        assert (after.center_x, after.center_y) == pytest.approx((expected.center_x, expected.center_y))
        assert wrap_angle(after.angle_rad - expected.angle_rad) == pytest.approx(0.0, abs=1e-12)
