"""Tests of the per-pixel training targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aegdn_core.errors import InputError
from aegdn_core.grasp import GraspRectangle
from aegdn_core.targets import WIDTH_SCALE_PX, GraspTargets, make_targets

HEIGHT = 120
WIDTH = 160
ANGLE_RAD = 0.5
RECT = GraspRectangle(center_x=80.0, center_y=60.0, angle_rad=ANGLE_RAD, opening_px=60.0, jaw_px=24.0)


def _pixel(rect: GraspRectangle, along_px: float, across_px: float) -> tuple[int, int]:
    """(row, column) of the pixel nearest to a point given in the rectangle's own axes."""
    axis = np.array([math.cos(rect.angle_rad), -math.sin(rect.angle_rad)])
    across = np.array([-axis[1], axis[0]])
    point = np.array([rect.center_x, rect.center_y]) + along_px * axis + across_px * across
    return round(point[1]), round(point[0])


def test_targets_are_float32_maps_of_the_requested_size() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH)
    assert isinstance(targets, GraspTargets)
    for target in targets:
        assert target.shape == (HEIGHT, WIDTH)
        assert target.dtype == np.float32


def test_pixel_at_rectangle_centre_has_quality_one_and_the_rectangles_angle_and_width() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH)
    row, col = _pixel(RECT, 0.0, 0.0)
    assert targets.quality[row, col] == 1.0
    assert targets.cos2[row, col] == pytest.approx(math.cos(2 * ANGLE_RAD), abs=1e-6)
    assert targets.sin2[row, col] == pytest.approx(math.sin(2 * ANGLE_RAD), abs=1e-6)
    assert targets.width[row, col] == pytest.approx(60.0 / WIDTH_SCALE_PX, abs=1e-6)


def test_pixel_at_rectangle_end_outside_the_centre_third_is_background() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH)
    row, col = _pixel(RECT, 0.4 * RECT.opening_px, 0.0)
    assert targets.quality[row, col] == 0.0
    assert targets.cos2[row, col] == 1.0
    assert targets.sin2[row, col] == 0.0
    assert targets.width[row, col] == 0.0


def test_centre_region_spans_the_full_jaw_across_the_axis() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH)
    inside = _pixel(RECT, 0.0, 0.4 * RECT.jaw_px)
    outside = _pixel(RECT, 0.0, 0.7 * RECT.jaw_px)
    assert targets.quality[inside] == 1.0
    assert targets.quality[outside] == 0.0


def test_centre_region_covers_about_a_third_of_the_rectangle_area() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH)
    expected = RECT.opening_px * RECT.jaw_px / 3
    assert targets.quality.sum() == pytest.approx(expected, rel=0.1)


def test_opening_above_the_width_scale_is_clipped_to_one() -> None:
    wide = GraspRectangle(center_x=80.0, center_y=60.0, angle_rad=0.0, opening_px=200.0, jaw_px=20.0)
    targets = make_targets([wide], HEIGHT, WIDTH)
    assert targets.width[60, 80] == 1.0
    assert targets.width.max() == 1.0


def test_later_rectangle_wins_where_centre_regions_overlap() -> None:
    first = GraspRectangle(center_x=80.0, center_y=60.0, angle_rad=0.0, opening_px=30.0, jaw_px=20.0)
    second = GraspRectangle(center_x=80.0, center_y=60.0, angle_rad=-0.7, opening_px=90.0, jaw_px=20.0)
    targets = make_targets([first, second], HEIGHT, WIDTH)
    assert targets.width[60, 80] == pytest.approx(90.0 / WIDTH_SCALE_PX, abs=1e-6)
    assert targets.sin2[60, 80] == pytest.approx(math.sin(-1.4), abs=1e-6)


def test_no_rectangles_give_all_background() -> None:
    targets = make_targets([], HEIGHT, WIDTH)
    assert not targets.quality.any()
    assert (targets.cos2 == 1.0).all()
    assert not targets.sin2.any()
    assert not targets.width.any()


def test_custom_width_scale_changes_the_width_target() -> None:
    targets = make_targets([RECT], HEIGHT, WIDTH, width_scale_px=120.0)
    row, col = _pixel(RECT, 0.0, 0.0)
    assert targets.width[row, col] == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize(("height", "width"), [(0, 10), (10, -1)])
def test_non_positive_target_size_is_rejected(height: int, width: int) -> None:
    with pytest.raises(InputError, match="target size must be positive"):
        make_targets([RECT], height, width)


@pytest.mark.parametrize("scale", [0.0, -5.0, math.inf])
def test_non_positive_width_scale_is_rejected(scale: float) -> None:
    with pytest.raises(InputError, match="width_scale_px must be positive"):
        make_targets([RECT], HEIGHT, WIDTH, width_scale_px=scale)


def test_rectangle_with_nan_field_is_rejected() -> None:
    broken = GraspRectangle(center_x=math.nan, center_y=60.0, angle_rad=0.0, opening_px=30.0, jaw_px=20.0)
    with pytest.raises(InputError, match="non-finite"):
        make_targets([broken], HEIGHT, WIDTH)


def test_a_graded_rectangle_marks_its_grade_and_the_stronger_of_two_overlapping_wins_in_any_order() -> None:
    shifted = GraspRectangle(RECT.center_x + 4.0, RECT.center_y, RECT.angle_rad + 0.6, RECT.opening_px, RECT.jaw_px)
    row, col = _pixel(RECT, 0.0, 0.0)
    for rectangles, grades in (([RECT, shifted], [0.5, 0.25]), ([shifted, RECT], [0.25, 0.5])):
        targets = make_targets(rectangles, HEIGHT, WIDTH, grades=grades)
        assert targets.quality[row, col] == 0.5
        assert targets.cos2[row, col] == pytest.approx(math.cos(2 * RECT.angle_rad), abs=1e-6)
        assert set(np.unique(targets.quality)) == {0.0, 0.25, 0.5}


@pytest.mark.parametrize("grades", [[1.5], [-0.1], [math.nan], [0.5, 0.5]])
def test_grades_outside_zero_to_one_or_not_one_per_rectangle_are_refused(grades: list[float]) -> None:
    with pytest.raises(InputError, match="grade"):
        make_targets([RECT], HEIGHT, WIDTH, grades=grades)
