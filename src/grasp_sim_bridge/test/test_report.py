"""The trial report: what counts as an attempt, the per-object table, the success and clearance rates."""

from __future__ import annotations

import json

import pytest

from grasp_sim_bridge.report import (
    UNKNOWN_OBJECT,
    PickRecord,
    TrialRecord,
    counted_attempts,
    format_report,
    summarize,
    summary_json,
)

HELD = PickRecord(executed=True, success=True, detected=True, stage="done", message="held")
DROPPED = PickRecord(executed=True, success=False, detected=True, stage="done", message="not held")
NOTHING = PickRecord(executed=False, success=False, detected=False, stage="detect", message="no grasp detected")
REJECTED = PickRecord(executed=False, success=False, detected=True, stage="check", message="every grasp rejected")


def single(index: int, name: str, pick: PickRecord | None, error: str = "") -> TrialRecord:
    picks = () if pick is None else (pick,)
    return TrialRecord(index, index, "single", (name,), picks, duration_s=2.0, error=error)


def clutter(index: int, names: tuple[str, ...], picks: tuple[PickRecord, ...]) -> TrialRecord:
    return TrialRecord(index, index, "clutter", names, picks, duration_s=6.0)


def test_single_trials_count_one_attempt_each_and_the_rate_is_held_over_trials() -> None:
    trials = [single(0, "duck", HELD), single(1, "duck", DROPPED), single(2, "mug", HELD), single(3, "mug", REJECTED)]
    summary = summarize(trials, "single")
    assert (summary.trials, summary.attempts, summary.successes) == (4, 4, 2)
    assert summary.success_rate == pytest.approx(0.5)
    assert summary.picks_attempted == 3
    assert summary.detections == 4
    rows = {row.name: (row.attempts, row.successes) for row in summary.rows}
    assert rows == {"duck": (2, 1), "mug": (2, 1)}


def test_a_single_trial_that_could_not_run_is_a_failed_attempt_with_its_error() -> None:
    (attempt,) = counted_attempts(single(0, "duck", None, error="reset_scene did not answer"))
    assert not attempt.success
    assert attempt.message == "reset_scene did not answer"
    summary = summarize([single(0, "duck", None, error="reset_scene did not answer")], "single")
    assert (summary.attempts, summary.successes, summary.errors) == (1, 0, 1)


def test_a_clutter_trial_counts_every_pick_and_a_grasp_on_the_cleared_table_apart() -> None:
    trial = TrialRecord(0, 0, "clutter", ("duck", "mug"), (HELD, DROPPED, HELD), 6.0,
                        false_empty_grasp=True, cleared=True)  # fmt: skip
    assert counted_attempts(trial) == [HELD, DROPPED, HELD]
    summary = summarize([trial, clutter(1, ("duck",), (DROPPED,))], "clutter")
    assert (summary.attempts, summary.successes) == (4, 2)
    assert (summary.false_empty_grasps, summary.cleared_tables) == (1, 1)
    assert "false grasps on an empty table: 1 of 1 cleared table(s)" in format_report(summary)
    assert summary_json(summary)["false_empty_grasps"] == 1


def test_a_clutter_trial_that_stops_with_objects_left_counts_the_last_look_as_a_failure() -> None:
    trial = clutter(0, ("duck", "mug"), (HELD, REJECTED))
    assert counted_attempts(trial) == [HELD, REJECTED]
    summary = summarize([trial], "clutter")
    assert summary.success_rate == pytest.approx(0.5)
    assert summary.clearance_rate == pytest.approx(0.5)


def test_clutter_picks_are_attributed_to_the_lifted_then_the_nearest_object() -> None:
    lifted = PickRecord(True, True, True, "done", "held", object_name="mug", target_name="duck")
    missed = PickRecord(True, False, True, "done", "not held", target_name="duck")
    blind = PickRecord(True, False, True, "done", "not held")
    summary = summarize([clutter(0, ("duck", "mug"), (lifted, missed, blind))], "clutter")
    rows = {row.name: (row.attempts, row.successes) for row in summary.rows}
    assert rows == {"mug": (1, 1), "duck": (1, 0), UNKNOWN_OBJECT: (1, 0)}


def test_the_table_lists_every_object_and_the_total_line() -> None:
    text = format_report(summarize([single(0, "duck_vhacd", HELD), single(1, "random_010", DROPPED)], "single"))
    lines = text.splitlines()
    assert lines[0].split() == ["object", "attempts", "held", "rate"]
    assert any(line.split() == ["duck_vhacd", "1", "1", "100.0%"] for line in lines)
    assert any(line.split() == ["random_010", "1", "0", "0.0%"] for line in lines)
    assert any(line.split() == ["all", "2", "1", "50.0%"] for line in lines)
    assert "success rate 50.0% (1/2) over 2 single trial(s)" in text
    assert "clearance" not in text


def test_the_clutter_report_adds_the_clearance_rate() -> None:
    text = format_report(summarize([clutter(0, ("duck", "mug"), (HELD, DROPPED, DROPPED))], "clutter"))
    assert "clearance 50.0% (1/2 objects removed)" in text


def test_the_json_summary_has_the_required_keys_and_round_trips() -> None:
    summary = summarize([single(0, "duck", HELD), single(1, "duck", NOTHING)], "single")
    data = json.loads(json.dumps(summary_json(summary, seed=3)))
    assert data["trials"] == 2
    assert data["successes"] == 1
    assert data["success_rate"] == pytest.approx(0.5)
    assert data["detections"] == 1
    assert data["picks_attempted"] == 1
    assert data["objects"] == {"duck": {"attempts": 2, "successes": 1}}
    assert data["seed"] == 3


def test_an_empty_run_reports_zero_rates_without_dividing_by_zero() -> None:
    summary = summarize([], "single")
    assert summary.success_rate == 0.0
    assert summary.clearance_rate == 0.0
    assert "success rate 0.0% (0/0)" in format_report(summary)
