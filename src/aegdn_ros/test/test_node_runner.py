"""``run_node``: the one main() body of the suite's nodes, at start-up failure and at Ctrl-C."""

from __future__ import annotations

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from aegdn_ros import node_runner


class InterruptedExecutor(SingleThreadedExecutor):
    """Ctrl-C at the worst moment: rclpy's SIGINT handler shuts the context down just before a wait."""

    def spin_once(self, timeout_sec: float | None = None) -> None:
        rclpy.shutdown()
        super().spin_once(timeout_sec)


def test_ctrl_c_just_before_the_executors_wait_ends_the_node_cleanly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(node_runner, "SingleThreadedExecutor", InterruptedExecutor)
    closed: list[str] = []
    status = node_runner.run_node(
        "runner_test", lambda: Node("runner_test"), (ValueError,), 1, lambda node: closed.append(node.get_name())
    )
    assert status == 0
    assert closed == ["runner_test"]


def test_a_start_up_error_gives_exit_status_1() -> None:
    def refuse() -> Node:
        raise ValueError("parameter 'weights' is empty")

    assert node_runner.run_node("runner_test", refuse, (ValueError,), 1) == 1
