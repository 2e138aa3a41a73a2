"""The calibrated quality threshold: how it is chosen from the views' best qualities, and the shipped record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from aegdn_core.calibration import (
    SHIPPED_THRESHOLD_FILE,
    THRESHOLD_STEP,
    ThresholdCalibration,
    calibrate_quality_threshold,
    read_calibration,
    shipped_quality_threshold,
)
from aegdn_core.errors import InputError
from aegdn_core.pipeline import default_weights_path

peaks = st.lists(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False), min_size=1, max_size=60)


@given(empty=peaks, objects=peaks, data=st.data())
def test_the_threshold_is_the_lowest_grid_value_that_at_most_the_allowed_empty_views_exceed(
    empty: list[float], objects: list[float], data: st.DataObject
) -> None:
    allowed = data.draw(st.integers(min_value=0, max_value=len(empty) - 1))
    calibration = calibrate_quality_threshold(empty, objects, allowed_empty_views=allowed)
    assert calibration.empty_views_with_grasp <= allowed
    steps = calibration.threshold / THRESHOLD_STEP
    assert abs(steps - round(steps)) < 1e-6, "the threshold lies on the 0.01 grid"
    lower = calibration.threshold - THRESHOLD_STEP
    if lower >= 0.0:
        assert sum(peak > lower for peak in empty) > allowed, "one grid step lower would let too many through"
    assert calibration.object_views_with_grasp == sum(peak > calibration.threshold for peak in objects)


def test_a_peak_on_the_grid_is_kept_out_by_it_and_object_views_only_show_the_cost() -> None:
    calibration = calibrate_quality_threshold([0.05, 0.15, 0.1], [0.9, 0.15, 0.16, 0.3])
    assert calibration.threshold == pytest.approx(0.15)
    assert calibration.empty_views_with_grasp == 0
    assert calibration.object_views_with_grasp == 3
    assert calibrate_quality_threshold([0.05, 0.151, 0.1], [], allowed_empty_views=0).threshold == pytest.approx(0.16)
    assert calibrate_quality_threshold([0.05, 0.15, 0.1], [], allowed_empty_views=1).threshold == pytest.approx(0.1)


def test_no_threshold_goes_below_zero() -> None:
    assert calibrate_quality_threshold([-1.0, -0.3], [0.5]).threshold == 0.0


@pytest.mark.parametrize(
    ("empty", "objects", "allowed", "words"),
    [
        ([], [0.5], 0, "at least one empty-table view"),
        ([0.1, 0.2], [0.5], 2, "allowed_empty_views must be in [0, 1]"),
        ([0.1], [0.5], -1, "allowed_empty_views must be in [0, 0]"),
        ([float("nan")], [0.5], 0, "must be finite"),
        ([0.1], [float("inf")], 0, "must be finite"),
    ],
)
def test_bad_calibration_input_is_one_clear_error(empty, objects, allowed, words) -> None:
    with pytest.raises(InputError, match=words.replace("[", r"\[").replace("]", r"\]")):
        calibrate_quality_threshold(empty, objects, allowed_empty_views=allowed)


def test_a_record_round_trips_through_json(tmp_path: Path) -> None:
    calibration = calibrate_quality_threshold([0.1, 0.12], [0.4, 0.05], weights="w.safetensors", seed=3)
    path = tmp_path / "threshold.json"
    path.write_text(json.dumps(calibration.as_json()))
    assert read_calibration(path) == calibration


@pytest.mark.parametrize("text", ["{", "[1, 2]", '{"threshold": 0.1}', '{"threshold": "x", "weights": "w"}'])
def test_a_damaged_record_is_one_clear_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "threshold.json"
    path.write_text(text)
    with pytest.raises(InputError, match="threshold calibration"):
        read_calibration(path)


def test_the_shipped_record_belongs_to_the_shipped_weights_and_holds_its_own_evidence() -> None:
    calibration = read_calibration(SHIPPED_THRESHOLD_FILE)
    assert calibration.weights == default_weights_path().name
    assert shipped_quality_threshold() == calibration.threshold
    again = calibrate_quality_threshold(
        calibration.empty_peaks, calibration.object_peaks, allowed_empty_views=calibration.allowed_empty_views
    )
    assert again.threshold == calibration.threshold, "the threshold is not the one its own peaks give"
    assert len(calibration.empty_peaks) >= 100
    assert len(calibration.object_peaks) == len(calibration.empty_peaks)
    assert calibration.object_views_with_grasp >= 0.9 * len(calibration.object_peaks), (
        "the threshold would leave more than a tenth of the views of an object without a grasp"
    )


def test_a_record_counts_the_views_with_a_grasp_on_each_side() -> None:
    record = calibrate_quality_threshold([0.1], [0.2]).as_json()
    assert isinstance(ThresholdCalibration.from_json(record), ThresholdCalibration)
    assert (record["empty_views_with_grasp"], record["object_views_with_grasp"]) == (0, 1)
