"""PoseHistory returns the arm pose at an image's timestamp."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aegdn_core.errors import InputError
from aegdn_core.pose_history import PoseHistory


def _pose(x_m: float, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[0, 3] = x_m
    return T


def test_a_time_between_two_close_samples_is_interpolated() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.00, _pose(0.0, 0.0))
    history.add(1.04, _pose(0.4, 40.0))
    found = history.lookup(1.01)
    assert found.interpolated
    assert found.T[0, 3] == pytest.approx(0.1)
    yaw = Rotation.from_matrix(found.T[:3, :3]).as_euler("xyz", degrees=True)[2]
    assert yaw == pytest.approx(10.0)


def test_an_exact_stamp_returns_that_sample() -> None:
    history = PoseHistory()
    history.add(2.0, _pose(0.2))
    history.add(3.0, _pose(0.3))
    found = history.lookup(3.0)
    assert not found.interpolated
    assert found.T[0, 3] == pytest.approx(0.3)


def test_the_nearest_sample_is_used_when_only_one_side_is_within_tolerance() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    history.add(2.0, _pose(2.0))
    found = history.lookup(1.03)
    assert not found.interpolated
    assert found.T[0, 3] == pytest.approx(1.0)
    assert found.nearest_gap_s == pytest.approx(0.03)


def test_a_time_far_from_every_sample_is_refused_with_the_gap() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    with pytest.raises(InputError, match=r"no pose within 50 ms .*nearest 500 ms away"):
        history.lookup(1.5)


def _add_later(history: PoseHistory, delay_s: float, t_s: float, T: np.ndarray) -> threading.Timer:
    timer = threading.Timer(delay_s, history.add, args=(t_s, T))
    timer.start()
    return timer


def test_a_lookup_waits_for_the_pose_that_arrives_after_the_image() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    timer = _add_later(history, 0.05, 1.1, _pose(1.1))
    found = history.lookup(1.1, wait_s=30.0)
    timer.join()
    assert not found.interpolated
    assert found.T[0, 3] == pytest.approx(1.1)


def test_without_a_wait_the_same_lookup_is_refused_at_once() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    timer = _add_later(history, 0.2, 1.1, _pose(1.1))
    with pytest.raises(InputError, match="nearest 100 ms away"):
        history.lookup(1.1)
    timer.join()


def test_a_wait_that_no_pose_ends_refuses_after_its_timeout() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    started = time.monotonic()
    with pytest.raises(InputError, match="nearest 500 ms away"):
        history.lookup(1.5, wait_s=0.05)
    assert time.monotonic() - started >= 0.05


def test_an_older_pose_arriving_during_the_wait_does_not_end_it() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(1.0, _pose(1.0))
    early = _add_later(history, 0.02, 1.05, _pose(1.05))
    late = _add_later(history, 0.1, 1.2, _pose(1.2))
    found = history.lookup(1.2, wait_s=30.0)
    early.join()
    late.join()
    assert found.T[0, 3] == pytest.approx(1.2)


def test_an_empty_history_is_refused() -> None:
    with pytest.raises(InputError, match="no pose received yet"):
        PoseHistory().lookup(0.0)


def test_time_going_backwards_restarts_the_history() -> None:
    history = PoseHistory(tolerance_s=0.05)
    history.add(10.0, _pose(10.0))
    history.add(1.0, _pose(1.0))
    assert len(history) == 1
    assert history.lookup(1.0).T[0, 3] == pytest.approx(1.0)


def test_old_samples_are_dropped_beyond_the_limit() -> None:
    history = PoseHistory(max_samples=3)
    for i in range(5):
        history.add(float(i), _pose(float(i)))
    assert len(history) == 3
    with pytest.raises(InputError, match="no pose within"):
        history.lookup(0.0)


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="tolerance_s >= 0"):
        PoseHistory(tolerance_s=-1.0)
