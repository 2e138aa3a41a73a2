"""The debug picture: quality heat map blended into the crop, grasp rectangles drawn over it."""

from __future__ import annotations

import numpy as np
import pytest

from aegdn_core.errors import InputError
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.preprocess import CropResize
from aegdn_core.visualize import (
    JAW_EDGE_RGB,
    OPENING_EDGE_RGB,
    blend_quality_map,
    draw_grasp_rectangles,
    render_detection,
)

HEIGHT, WIDTH = 60, 80
CROP = CropResize(x0=10, y0=0, size_px=60, output_size=30)


def _grey() -> np.ndarray:
    return np.full((HEIGHT, WIDTH, 3), 128, dtype=np.uint8)


def _quality(left: float, right: float) -> np.ndarray:
    quality = np.full((30, 30), left, dtype=np.float32)
    quality[:, 15:] = right
    return quality


def test_pixels_outside_the_crop_are_unchanged_and_inside_are_tinted() -> None:
    image = _grey()
    blended = blend_quality_map(image, _quality(0.0, 1.0), CROP)
    np.testing.assert_array_equal(blended[:, :10], image[:, :10])
    np.testing.assert_array_equal(blended[:, 70:], image[:, 70:])
    assert np.any(blended[:, 10:70] != 128)


def test_high_quality_shows_red_and_low_quality_shows_blue() -> None:
    blended = blend_quality_map(_grey(), _quality(0.0, 1.0), CROP).astype(int)
    low = blended[30, 20]  # left half of the crop: quality 0
    high = blended[30, 60]  # right half: quality 1
    assert low[2] > low[0]
    assert high[0] > high[2]


def test_quality_outside_zero_to_one_is_clipped() -> None:
    np.testing.assert_array_equal(
        blend_quality_map(_grey(), _quality(-5.0, 7.0), CROP), blend_quality_map(_grey(), _quality(0.0, 1.0), CROP)
    )


def test_alpha_zero_leaves_the_colour_image_as_it_was() -> None:
    image = _grey()
    np.testing.assert_array_equal(blend_quality_map(image, _quality(0.0, 1.0), CROP, alpha=0.0), image)


def test_blending_never_modifies_its_input() -> None:
    image = _grey()
    blend_quality_map(image, _quality(0.0, 1.0), CROP)
    assert np.all(image == 128)


def test_a_quality_map_of_the_wrong_size_is_refused() -> None:
    with pytest.raises(InputError, match=r"quality map must be \[30, 30\]"):
        blend_quality_map(_grey(), np.zeros((20, 20), np.float32), CROP)


def test_a_crop_outside_the_image_is_refused() -> None:
    with pytest.raises(InputError, match="does not fit the image"):
        blend_quality_map(_grey(), np.zeros((30, 30), np.float32), CropResize(x0=40, y0=0, size_px=60, output_size=30))


def test_an_alpha_outside_zero_to_one_is_refused() -> None:
    with pytest.raises(InputError, match=r"alpha must lie in \[0, 1\]"):
        blend_quality_map(_grey(), _quality(0.0, 1.0), CROP, alpha=1.5)


def test_a_colour_image_that_is_not_rgb_uint8_is_refused() -> None:
    with pytest.raises(InputError, match=r"colour image must be \[H, W, 3\] uint8"):
        draw_grasp_rectangles(np.zeros((HEIGHT, WIDTH), np.float32), [])


def test_a_horizontal_grasp_gets_opening_edges_along_x_and_jaw_edges_along_y() -> None:
    grasp = DetectedGrasp(GraspRectangle(40.0, 30.0, 0.0, opening_px=40.0, jaw_px=20.0), quality=0.9)
    drawn = draw_grasp_rectangles(np.zeros((HEIGHT, WIDTH, 3), np.uint8), [grasp])
    assert tuple(drawn[20, 40]) == OPENING_EDGE_RGB  # edge along the opening, above the centre
    assert tuple(drawn[30, 20]) == JAW_EDGE_RGB  # jaw edge at the left end
    assert tuple(drawn[30, 40]) == JAW_EDGE_RGB  # centre dot
    assert tuple(drawn[5, 5]) == (0, 0, 0)


def test_drawing_never_modifies_its_input() -> None:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    draw_grasp_rectangles(image, [DetectedGrasp(GraspRectangle(40.0, 30.0, 0.5, 30.0, 15.0), 0.5)])
    assert not image.any()


def test_the_best_grasp_is_drawn_thicker_than_the_others() -> None:
    best = DetectedGrasp(GraspRectangle(20.0, 30.0, 0.0, 20.0, 20.0), 0.9)
    other = DetectedGrasp(GraspRectangle(60.0, 30.0, 0.0, 20.0, 20.0), 0.5)
    drawn = draw_grasp_rectangles(np.zeros((HEIGHT, WIDTH, 3), np.uint8), [best, other])
    painted_left = np.count_nonzero(drawn[:, :40].any(axis=2))
    painted_right = np.count_nonzero(drawn[:, 40:].any(axis=2))
    assert painted_left > painted_right


def test_the_debug_picture_blends_then_draws() -> None:
    grasp = DetectedGrasp(GraspRectangle(40.0, 30.0, 0.0, opening_px=40.0, jaw_px=20.0), quality=0.9)
    picture = render_detection(_grey(), _quality(0.0, 1.0), CROP, [grasp])
    assert picture.shape == (HEIGHT, WIDTH, 3)
    assert tuple(picture[30, 20]) == JAW_EDGE_RGB
    assert np.any(picture[45, 55] != 128)
