"""Tests of aegdn_core.postprocess: wrap-safe decoding, peak finding and undoing the crop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import gaussian_filter

from aegdn_core.errors import InputError
from aegdn_core.geometry import angle_difference_rad
from aegdn_core.postprocess import (
    WIDTH_SCALE_PX,
    PostprocessConfig,
    best_grasp,
    decode_maps,
    detect_grasps,
    grasps_from_decoded,
)
from aegdn_core.preprocess import CropResize

SIZE_PX = 100
# SPEC §5's blur: these maps' blobs are drawn for it (the default blurs quality 4x wider).
CONFIG = PostprocessConfig(quality_sigma_px=2.0)
# (row, column), peak quality, angle, opening in pixels
BLOB_A = ((30, 25), 0.9, None, 60.0)  # angle alternates between +89 and -89 degrees
BLOB_B = ((70, 75), 0.6, math.radians(30.0), 30.0)
REGION_HALF_PX = 10


def gaussian_blob(row: int, column: int, peak: float, sigma_px: float) -> np.ndarray:
    rows, columns = np.mgrid[0:SIZE_PX, 0:SIZE_PX]
    return peak * np.exp(-((rows - row) ** 2 + (columns - column) ** 2) / (2 * sigma_px**2))


def two_blob_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Raw network maps (quality, cos 2θ, sin 2θ, width / 150) with blobs A and B."""
    quality = gaussian_blob(*BLOB_A[0], BLOB_A[1], 4.0) + gaussian_blob(*BLOB_B[0], BLOB_B[1], 4.0)
    angle = np.zeros((SIZE_PX, SIZE_PX))
    width = np.zeros((SIZE_PX, SIZE_PX))
    for (row, column), _, angle_rad, opening_px in (BLOB_A, BLOB_B):
        region = np.s_[
            row - REGION_HALF_PX : row + REGION_HALF_PX + 1,
            column - REGION_HALF_PX : column + REGION_HALF_PX + 1,
        ]
        if angle_rad is None:
            checkerboard = (np.indices((SIZE_PX, SIZE_PX)).sum(axis=0) % 2 == 0)[region]
            angle[region] = np.where(checkerboard, math.radians(89.0), math.radians(-89.0))
        else:
            angle[region] = angle_rad
        width[region] = opening_px / WIDTH_SCALE_PX
    return quality, np.cos(2 * angle), np.sin(2 * angle), width


def test_default_config_uses_the_reference_values_but_a_wider_quality_blur() -> None:
    default = PostprocessConfig()
    assert (default.quality_sigma_px, default.angle_sigma_px, default.width_sigma_px) == (8.0, 2.0, 1.0)
    assert (default.min_peak_distance_px, default.quality_threshold) == (20, 0.2)
    assert (default.width_scale_px, default.jaw_to_opening_ratio) == (150.0, 0.5)


def test_the_wider_default_blur_moves_the_peak_from_a_rim_spot_to_the_middle_of_the_region() -> None:
    # A graspable region (a disc of quality 0.8) with one slightly better spot on its rim.
    rows, columns = np.mgrid[0:SIZE_PX, 0:SIZE_PX]
    quality = np.where((rows - 50) ** 2 + (columns - 50) ** 2 <= 14**2, 0.8, 0.0)
    quality[48:53, 58:63] = 1.0
    zeros = np.zeros_like(quality)
    maps = (quality, zeros + 1.0, zeros, zeros + 0.2)
    spec = best_grasp(*maps, config=CONFIG).rectangle
    wide = best_grasp(*maps, config=PostprocessConfig()).rectangle
    assert (spec.center_x, spec.center_y) == pytest.approx((60, 50), abs=1.0)  # on the rim spot
    assert (wide.center_x, wide.center_y) == pytest.approx((50, 50), abs=3.0)


def test_two_blobs_give_two_grasps_best_first_with_their_angle_and_width() -> None:
    grasps = detect_grasps(*two_blob_maps(), CONFIG)
    assert len(grasps) == 2
    first, second = grasps
    assert first.quality > second.quality
    assert (first.rectangle.center_y, first.rectangle.center_x) == BLOB_A[0]
    assert (second.rectangle.center_y, second.rectangle.center_x) == BLOB_B[0]
    assert angle_difference_rad(first.rectangle.angle_rad, math.pi / 2) < math.radians(1.0)
    assert second.rectangle.angle_rad == pytest.approx(math.radians(30.0), abs=1e-4)
    assert first.rectangle.opening_px == pytest.approx(60.0, abs=1e-3)
    assert second.rectangle.opening_px == pytest.approx(30.0, abs=1e-3)
    assert first.rectangle.jaw_px == pytest.approx(30.0, abs=1e-3)


def test_grasps_from_maps_decoded_once_are_the_grasps_detect_grasps_finds() -> None:
    maps = two_blob_maps()
    crop = CropResize(x0=40, y0=10, size_px=200, output_size=SIZE_PX)
    decoded = decode_maps(*maps, CONFIG)
    assert grasps_from_decoded(decoded, CONFIG, crop) == detect_grasps(*maps, CONFIG, crop=crop)
    assert len(grasps_from_decoded(decoded, CONFIG)) == 2


def test_smoothing_the_raw_angle_would_have_lost_the_near_vertical_grasp() -> None:
    # Why decode_maps smooths cos 2θ and sin 2θ: averaging +89° and -89° gives about 0°.
    quality, cos2, sin2, width = two_blob_maps()
    raw_angle = np.arctan2(sin2, cos2) / 2
    naive = gaussian_filter(raw_angle, CONFIG.angle_sigma_px)[BLOB_A[0]]
    assert abs(naive) < math.radians(5.0)
    decoded = decode_maps(quality, cos2, sin2, width, CONFIG)
    assert abs(decoded.angle_rad[BLOB_A[0]]) == pytest.approx(math.pi / 2, abs=math.radians(1.0))


def test_decoded_maps_are_float32_and_in_range() -> None:
    decoded = decode_maps(*two_blob_maps(), CONFIG)
    for array in decoded:
        assert array.shape == (SIZE_PX, SIZE_PX)
        assert array.dtype == np.float32
    assert decoded.angle_rad.min() >= -math.pi / 2
    assert decoded.angle_rad.max() < math.pi / 2
    assert decoded.opening_px.min() >= 0.0


def test_negative_width_output_decodes_to_a_closed_gripper() -> None:
    maps = two_blob_maps()
    decoded = decode_maps(maps[0], maps[1], maps[2], -np.ones((SIZE_PX, SIZE_PX)), CONFIG)
    assert decoded.opening_px.max() == 0.0


@pytest.mark.parametrize("leading", [(1,), (1, 1)])
def test_maps_with_batch_and_channel_axes_decode_alike(leading: tuple[int, ...]) -> None:
    maps = two_blob_maps()
    expected = detect_grasps(*maps, CONFIG)
    reshaped = [m.reshape(*leading, SIZE_PX, SIZE_PX).astype(np.float32) for m in maps]
    got = detect_grasps(*reshaped, CONFIG)
    assert [(g.rectangle.center_x, g.rectangle.center_y) for g in got] == [
        (g.rectangle.center_x, g.rectangle.center_y) for g in expected
    ]
    assert [g.quality for g in got] == pytest.approx([g.quality for g in expected], abs=1e-6)


def test_decoding_leaves_its_inputs_alone() -> None:
    maps = two_blob_maps()
    before = [m.copy() for m in maps]
    detect_grasps(*maps, CONFIG)
    for array, original in zip(maps, before, strict=True):
        np.testing.assert_array_equal(array, original)


def test_peaks_closer_than_the_minimum_distance_collapse_to_one() -> None:
    quality = gaussian_blob(50, 40, 0.9, 2.0) + gaussian_blob(50, 50, 0.8, 2.0)
    zeros = np.zeros_like(quality)
    maps = (quality, np.ones_like(quality), zeros, zeros)
    near = detect_grasps(*maps, CONFIG)
    assert [(g.rectangle.center_x, g.rectangle.center_y) for g in near] == [(40.0, 50.0)]
    spread = detect_grasps(*maps, dataclasses.replace(CONFIG, min_peak_distance_px=5))
    assert len(spread) == 2


def test_a_flat_plateau_gives_one_grasp() -> None:
    quality = np.zeros((SIZE_PX, SIZE_PX))
    quality[40:50, 60:70] = 1.0
    zeros = np.zeros_like(quality)
    config = dataclasses.replace(CONFIG, quality_sigma_px=0.0)
    grasps = detect_grasps(quality, np.ones_like(quality), zeros, zeros, config)
    assert len(grasps) == 1
    assert grasps[0].quality == 1.0


def test_threshold_filters_weak_peaks() -> None:
    grasps = detect_grasps(*two_blob_maps(), dataclasses.replace(CONFIG, quality_threshold=0.5))
    assert [(g.rectangle.center_y, g.rectangle.center_x) for g in grasps] == [BLOB_A[0]]
    assert detect_grasps(*two_blob_maps(), dataclasses.replace(CONFIG, quality_threshold=0.95)) == []


def test_max_grasps_keeps_only_the_best() -> None:
    grasps = detect_grasps(*two_blob_maps(), dataclasses.replace(CONFIG, max_grasps=1))
    assert [(g.rectangle.center_y, g.rectangle.center_x) for g in grasps] == [BLOB_A[0]]


def test_crop_undo_maps_centres_and_lengths_back_to_the_original_image() -> None:
    crop = CropResize(x0=170, y0=90, size_px=200, output_size=SIZE_PX)
    grasps = detect_grasps(*two_blob_maps(), CONFIG, crop=crop)
    first = grasps[0].rectangle
    (row, column), *_ = BLOB_A
    assert (first.center_x, first.center_y) == pytest.approx(crop.to_image(column, row))
    assert (first.center_x, first.center_y) == pytest.approx((220.5, 150.5))
    assert first.opening_px == pytest.approx(120.0, abs=1e-2)
    assert first.jaw_px == pytest.approx(60.0, abs=1e-2)
    assert grasps[1].rectangle.angle_rad == pytest.approx(math.radians(30.0), abs=1e-4)


def test_best_grasp_ignores_the_threshold() -> None:
    quality, cos2, sin2, width = two_blob_maps()
    config = dataclasses.replace(CONFIG, quality_threshold=0.99)
    assert detect_grasps(quality * 0.1, cos2, sin2, width, config) == []
    best = best_grasp(quality * 0.1, cos2, sin2, width, config)
    assert (best.rectangle.center_y, best.rectangle.center_x) == BLOB_A[0]
    assert best.quality < 0.1


def test_best_grasp_undoes_the_crop() -> None:
    crop = CropResize(x0=10, y0=20, size_px=SIZE_PX, output_size=SIZE_PX)
    best = best_grasp(*two_blob_maps(), CONFIG, crop=crop)
    assert (best.rectangle.center_x, best.rectangle.center_y) == (35.0, 50.0)


def test_decoding_rejects_maps_of_different_sizes() -> None:
    quality, cos2, sin2, width = two_blob_maps()
    with pytest.raises(InputError, match="output maps differ in size"):
        decode_maps(quality, cos2, sin2, width[:50], CONFIG)


def test_decoding_rejects_a_batch_of_several_maps() -> None:
    quality, cos2, sin2, width = two_blob_maps()
    with pytest.raises(InputError, match=r"quality map must be \[S, S\]"):
        decode_maps(np.stack([quality, quality]), cos2, sin2, width, CONFIG)


def test_decoding_rejects_non_finite_maps() -> None:
    quality, cos2, sin2, width = two_blob_maps()
    sin2 = sin2.copy()
    sin2[3, 3] = np.nan
    with pytest.raises(InputError, match="sin2 map contains non-finite values"):
        decode_maps(quality, cos2, sin2, width, CONFIG)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("quality_sigma_px", -1.0, "quality_sigma_px must be finite and non-negative"),
        ("angle_sigma_px", math.nan, "angle_sigma_px must be finite and non-negative"),
        ("width_sigma_px", math.inf, "width_sigma_px must be finite and non-negative"),
        ("min_peak_distance_px", 0, "min_peak_distance_px must be at least 1"),
        ("quality_threshold", math.nan, "quality_threshold must be finite"),
        ("max_grasps", 0, "max_grasps must be at least 1"),
        ("width_scale_px", 0.0, "width_scale_px must be finite and positive"),
        ("jaw_to_opening_ratio", -0.5, "jaw_to_opening_ratio must be finite and positive"),
    ],
)
def test_config_rejects_unusable_values(field: str, value: float, message: str) -> None:
    with pytest.raises(InputError, match=message):
        PostprocessConfig(**{field: value})


def test_a_maximum_in_the_ignored_border_never_becomes_a_grasp() -> None:
    size = 60
    quality = np.zeros((size, size))
    quality[30, 30] = 0.5
    quality[1, 58] = 0.9  # a spurious corner maximum
    cos2, sin2, width = np.ones_like(quality), np.zeros_like(quality), np.full_like(quality, 0.2)
    sharp = {"quality_sigma_px": 0.0, "angle_sigma_px": 0.0, "width_sigma_px": 0.0, "min_peak_distance_px": 3}
    plain = PostprocessConfig(**sharp, quality_threshold=0.1)
    guarded = PostprocessConfig(**sharp, quality_threshold=0.1, ignore_border_px=3)
    assert best_grasp(quality, cos2, sin2, width, plain).rectangle.center_x == 58
    assert best_grasp(quality, cos2, sin2, width, guarded).rectangle.center_x == 30
    assert [g.rectangle.center_x for g in detect_grasps(quality, cos2, sin2, width, guarded)] == [30]


def test_a_negative_border_is_refused() -> None:
    with pytest.raises(InputError, match="ignore_border_px"):
        PostprocessConfig(ignore_border_px=-1)


@settings(max_examples=60, deadline=None)
@given(
    height=st.integers(1, 70),
    width=st.integers(1, 70),
    sigma_px=st.sampled_from([0.5, 1.0, 2.0, 3.7, 8.0, 12.0]),
    seed=st.integers(0, 2**16),
)
def test_decoding_smooths_exactly_as_scipys_gaussian_filter(
    height: int, width: int, sigma_px: float, seed: int
) -> None:
    # OpenCV does the smoothing for speed; SPEC's decoding is defined by SciPy's filter, even for kernels
    # wider than the map (reflected again and again at its edges).
    rng = np.random.default_rng(seed)
    maps = rng.random((4, height, width))
    config = PostprocessConfig(quality_sigma_px=sigma_px, angle_sigma_px=sigma_px, width_sigma_px=sigma_px)
    decoded = decode_maps(*maps, config=config)
    assert np.allclose(decoded.quality, gaussian_filter(maps[0], sigma_px), rtol=0, atol=1e-6)
    expected_angle = np.arctan2(gaussian_filter(maps[2], sigma_px), gaussian_filter(maps[1], sigma_px)) / 2
    expected_angle = np.where(expected_angle >= math.pi / 2, expected_angle - math.pi, expected_angle)
    assert np.allclose(decoded.angle_rad, expected_angle, rtol=0, atol=1e-5)
