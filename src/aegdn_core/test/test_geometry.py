"""Tests of aegdn_core.geometry: exact IoU, angle wrap and the rectangle success metric."""

from __future__ import annotations

import math

import pytest

from aegdn_core.errors import InputError
from aegdn_core.geometry import (
    JACCARD_THRESHOLDS,
    angle_difference_rad,
    is_grasp_correct,
    rectangle_iou,
    rectangle_polygon,
)
from aegdn_core.grasp import GraspRectangle


def axis_aligned(x_min: float, y_min: float, width: float, height: float) -> GraspRectangle:
    """An angle-0 rectangle covering ``[x_min, x_min + width] x [y_min, y_min + height]``."""
    return GraspRectangle(x_min + width / 2, y_min + height / 2, 0.0, width, height)


def test_polygon_area_is_opening_times_jaw() -> None:
    rect = GraspRectangle(40.0, 30.0, 0.7, 60.0, 20.0)
    assert rectangle_polygon(rect).area == pytest.approx(1200.0)


def test_polygon_of_angle_zero_rectangle_has_the_expected_bounds() -> None:
    assert rectangle_polygon(axis_aligned(10.0, 20.0, 30.0, 40.0)).bounds == pytest.approx((10.0, 20.0, 40.0, 60.0))


def test_iou_of_identical_rectangles_is_one() -> None:
    rect = GraspRectangle(100.0, 80.0, 0.4, 50.0, 25.0)
    assert rectangle_iou(rect, rect) == pytest.approx(1.0)


def test_iou_of_disjoint_rectangles_is_zero() -> None:
    assert rectangle_iou(axis_aligned(0, 0, 10, 10), axis_aligned(50, 50, 10, 10)) == 0.0


def test_iou_of_hand_computed_axis_aligned_overlap_is_exact() -> None:
    # [0,100]x[0,50] and [50,150]x[0,100]: overlap 50*50 = 2500, union 5000 + 10000 - 2500.
    a = axis_aligned(0.0, 0.0, 100.0, 50.0)
    b = axis_aligned(50.0, 0.0, 100.0, 100.0)
    assert rectangle_iou(a, b) == pytest.approx(2500.0 / 12500.0, abs=1e-12)
    assert rectangle_iou(b, a) == pytest.approx(0.2, abs=1e-12)


def test_iou_of_square_turned_a_quarter_is_one() -> None:
    square = GraspRectangle(20.0, 20.0, 0.0, 10.0, 10.0)
    turned = GraspRectangle(20.0, 20.0, math.pi / 2, 10.0, 10.0)
    assert rectangle_iou(square, turned) == pytest.approx(1.0)


def test_iou_of_rotated_rectangle_is_less_than_one() -> None:
    rect = GraspRectangle(20.0, 20.0, 0.0, 40.0, 10.0)
    rotated = GraspRectangle(20.0, 20.0, math.radians(45), 40.0, 10.0)
    assert 0.0 < rectangle_iou(rect, rotated) < 0.5


def test_iou_of_two_degenerate_rectangles_is_zero() -> None:
    line = GraspRectangle(5.0, 5.0, 0.0, 10.0, 0.0)
    assert rectangle_iou(line, line) == 0.0


@pytest.mark.parametrize(
    ("a_deg", "b_deg", "expected_deg"),
    [
        (89.0, -89.0, 2.0),
        (-89.0, 89.0, 2.0),
        (0.0, 180.0, 0.0),
        (10.0, 100.0, 90.0),
        (0.0, 90.0, 90.0),
        (30.0, 0.0, 30.0),
        (170.0, -170.0, 20.0),
    ],
)
def test_angle_difference_wraps_modulo_pi(a_deg: float, b_deg: float, expected_deg: float) -> None:
    difference = angle_difference_rad(math.radians(a_deg), math.radians(b_deg))
    assert difference == pytest.approx(math.radians(expected_deg), abs=1e-12)
    assert 0.0 <= difference <= math.pi / 2


def test_jaccard_thresholds_are_those_of_the_paper() -> None:
    assert JACCARD_THRESHOLDS == (0.25, 0.30, 0.35)


def test_grasp_with_iou_one_third_passes_at_low_thresholds_and_fails_at_035() -> None:
    # Same size, shifted by half its opening: IoU = 50 / 150 = 1/3.
    truth = axis_aligned(0.0, 0.0, 100.0, 50.0)
    prediction = axis_aligned(50.0, 0.0, 100.0, 50.0)
    assert rectangle_iou(prediction, truth) == pytest.approx(1.0 / 3.0)
    results = [is_grasp_correct(prediction, [truth], threshold) for threshold in JACCARD_THRESHOLDS]
    assert results == [True, True, False]


def test_grasp_is_correct_if_any_truth_matches() -> None:
    prediction = GraspRectangle(50.0, 50.0, 0.0, 40.0, 20.0)
    far_away = GraspRectangle(300.0, 300.0, 0.0, 40.0, 20.0)
    assert not is_grasp_correct(prediction, [far_away])
    assert is_grasp_correct(prediction, [far_away, prediction])


def test_grasp_with_full_overlap_but_wrong_angle_is_not_correct() -> None:
    truth = GraspRectangle(50.0, 50.0, 0.0, 40.0, 40.0)
    prediction = GraspRectangle(50.0, 50.0, math.radians(31.0), 40.0, 40.0)
    assert rectangle_iou(prediction, truth) > 0.25
    assert not is_grasp_correct(prediction, [truth])


def test_grasp_within_thirty_degrees_across_the_wrap_is_correct() -> None:
    truth = GraspRectangle(50.0, 50.0, math.radians(-85.0), 60.0, 30.0)
    prediction = GraspRectangle(50.0, 50.0, math.radians(85.0), 60.0, 30.0)
    assert is_grasp_correct(prediction, [truth])


def test_grasp_with_no_truths_is_not_correct() -> None:
    assert not is_grasp_correct(GraspRectangle(0.0, 0.0, 0.0, 10.0, 5.0), [])


@pytest.mark.parametrize("threshold", [-0.1, 1.0, math.nan])
def test_success_test_rejects_an_iou_threshold_outside_unit_interval(threshold: float) -> None:
    rect = GraspRectangle(0.0, 0.0, 0.0, 10.0, 5.0)
    with pytest.raises(InputError, match="iou_threshold must lie in"):
        is_grasp_correct(rect, [rect], iou_threshold=threshold)


@pytest.mark.parametrize("limit", [-0.1, 2.0])
def test_success_test_rejects_an_angle_limit_outside_quarter_turn(limit: float) -> None:
    rect = GraspRectangle(0.0, 0.0, 0.0, 10.0, 5.0)
    with pytest.raises(InputError, match="max_angle_difference_rad must lie in"):
        is_grasp_correct(rect, [rect], max_angle_difference_rad=limit)
