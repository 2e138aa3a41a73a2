"""How a round of picks goes on and ends: a cleared table, failures in a row, the pick budget, a first hold."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from grasp_sim_bridge.pick_rounds import (
    END_CLEARED,
    END_CONSECUTIVE_FAILURES,
    END_HELD,
    END_PICKS_USED,
    RoundEnd,
    RoundRules,
    pick_until_done,
)
from grasp_sim_bridge.report import PickRecord

HELD = PickRecord(executed=True, success=True, detected=True, stage="done", message="held")
DROPPED = PickRecord(executed=True, success=False, detected=True, stage="outcome", message="not held")


class Table:
    """A scripted scene: picks come from ``outcomes``; a held pick takes one of ``objects`` away."""

    def __init__(self, objects: int, outcomes: list[PickRecord], grasp_on_empty: bool = False) -> None:
        self.objects = objects
        self._outcomes: Iterator[PickRecord] = iter(outcomes)
        self.grasp_on_empty = grasp_on_empty
        self.asked_on_empty = 0

    def pick(self) -> PickRecord:
        outcome = next(self._outcomes)
        self.objects -= outcome.success
        return outcome

    def left(self) -> int:
        return self.objects

    def reports_a_grasp(self) -> bool:
        self.asked_on_empty += 1
        return self.grasp_on_empty


def _play(table: Table, rules: RoundRules) -> RoundEnd:
    return pick_until_done(table.pick, table.left, table.reports_a_grasp, rules)


def test_a_cleared_table_ends_the_round_and_a_grasp_reported_there_is_kept_apart() -> None:
    table = Table(2, [HELD, DROPPED, HELD], grasp_on_empty=True)
    played = _play(table, RoundRules(budget=10, stop_after_failures=3))
    assert played.end == END_CLEARED
    assert played.picks == (HELD, DROPPED, HELD), "no pick on the empty table"
    assert played.false_empty_grasp
    assert table.asked_on_empty == 1


def test_failures_in_a_row_end_the_round_but_a_hold_resets_the_count() -> None:
    table = Table(5, [DROPPED, DROPPED, HELD, DROPPED, DROPPED, DROPPED, HELD])
    played = _play(table, RoundRules(budget=20, stop_after_failures=3))
    assert played.end == END_CONSECUTIVE_FAILURES
    assert len(played.picks) == 6
    assert not played.false_empty_grasp
    assert table.asked_on_empty == 0, "the predictor is asked about an empty table only"


def test_the_budget_bounds_a_round() -> None:
    played = _play(Table(5, [HELD, DROPPED] * 5), RoundRules(budget=4, stop_after_failures=3))
    assert (played.end, len(played.picks)) == (END_PICKS_USED, 4)


def test_an_isolated_object_stops_at_its_first_hold_when_it_stays_on_the_table() -> None:
    table = Table(1, [DROPPED, HELD, HELD])
    table.pick = lambda: next(table._outcomes)  # type: ignore[method-assign]  # held, but left on the table
    played = _play(table, RoundRules(budget=3, stop_after_failures=3, stop_at_first_success=True))
    assert (played.end, played.picks) == (END_HELD, (DROPPED, HELD))


def test_rules_need_at_least_one_pick() -> None:
    with pytest.raises(ValueError, match="must be >= 1"):
        RoundRules(budget=0, stop_after_failures=3)
