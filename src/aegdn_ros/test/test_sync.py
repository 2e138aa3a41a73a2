"""Approximate-time pairing and the newest-wins slot."""

from __future__ import annotations

import threading

import pytest

from aegdn_ros.sync import ApproximatePairer, LatestSlot

MS = 1_000_000


def test_items_within_the_slop_pair_up_in_either_arrival_order() -> None:
    pairer: ApproximatePairer[str, str] = ApproximatePairer(slop_ns=10 * MS)
    assert pairer.add_first(100 * MS, "c0") is None
    pair = pairer.add_second(105 * MS, "d0")
    assert pair is not None
    assert (pair.first, pair.second) == ("c0", "d0")
    assert pairer.add_second(200 * MS, "d1") is None
    pair = pairer.add_first(198 * MS, "c1")
    assert pair is not None
    assert (pair.first, pair.second, pair.first_stamp_ns) == ("c1", "d1", 198 * MS)


def test_items_further_apart_than_the_slop_do_not_pair() -> None:
    pairer: ApproximatePairer[str, str] = ApproximatePairer(slop_ns=10 * MS)
    assert pairer.add_first(100 * MS, "c0") is None
    assert pairer.add_second(120 * MS, "d0") is None


def test_the_nearest_candidate_is_chosen() -> None:
    pairer: ApproximatePairer[str, str] = ApproximatePairer(slop_ns=20 * MS)
    pairer.add_first(100 * MS, "far")
    pairer.add_first(113 * MS, "near")
    pair = pairer.add_second(115 * MS, "d")
    assert pair is not None
    assert pair.first == "near"
    assert pairer.unmatched_dropped == 1


def test_full_queues_drop_their_oldest_item_and_count_it() -> None:
    pairer: ApproximatePairer[int, int] = ApproximatePairer(slop_ns=1, queue_size=2)
    for i in range(4):
        pairer.add_first(i * 100 * MS, i)
    assert pairer.unmatched_dropped == 2
    assert pairer.add_second(0, -1) is None


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="slop_ns >= 0"):
        ApproximatePairer(slop_ns=-1)


def test_the_slot_hands_over_only_the_newest_item_and_counts_the_rest() -> None:
    slot: LatestSlot[int] = LatestSlot()
    for i in range(5):
        slot.put(i)
    assert slot.take() == 4
    assert slot.skipped == 4
    assert slot.take() is None


def test_taking_waits_for_an_item_from_another_thread() -> None:
    slot: LatestSlot[str] = LatestSlot()
    timer = threading.Timer(0.05, slot.put, args=("frame",))
    timer.start()
    assert slot.take(timeout_s=5.0) == "frame"
    timer.join()


def test_next_waits_for_an_item_and_close_releases_it_for_good() -> None:
    slot: LatestSlot[str] = LatestSlot()
    timer = threading.Timer(0.05, slot.put, args=("frame",))
    timer.start()
    assert slot.next() == "frame"
    timer.join()
    released: list[str | None] = []
    consumer = threading.Thread(target=lambda: released.append(slot.next()))
    consumer.start()
    slot.close()
    consumer.join(timeout=5.0)
    assert released == [None]
    slot.put("late")
    assert slot.next() is None
