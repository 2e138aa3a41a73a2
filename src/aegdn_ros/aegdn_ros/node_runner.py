"""One ``main()`` body for every node of the suite: init, spin, shut down cleanly.

A node whose parameters are unusable exits with status 1 after one FATAL line (no traceback); Ctrl-C and an
external shutdown end the spin normally.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node

__all__ = ["run_node", "shutdown_as_interruption"]

N = TypeVar("N", bound=Node)

EXECUTOR_DRAIN_S = 0.1
"""rclpy 7.1's ``Executor.shutdown`` does not wait for callbacks already handed to its threads: give them
this long before their node is destroyed, or each prints "exception was never retrieved"."""


@contextmanager
def shutdown_as_interruption(context: Context | None = None) -> Iterator[None]:
    """Turn rclpy's ``RCLError`` into ``ExternalShutdownException`` when Ctrl-C has shut ``context`` down.

    rclpy raises ``RCLError`` (a ``RuntimeError``), not ``ExternalShutdownException``, when the context
    ends just before an executor builds its wait set or during a blocking call such as ``wait_for_all_acked``.
    """
    try:
        yield
    except RuntimeError:
        if rclpy.ok(context=context):
            raise
        raise ExternalShutdownException() from None


def run_node(
    node_name: str,
    make_node: Callable[[], N],
    startup_errors: tuple[type[Exception], ...],
    num_threads: int = 4,
    before_shutdown: Callable[[N], None] | None = None,
    args: list[str] | None = None,
) -> int:
    """Run the node ``make_node()`` builds until Ctrl-C; returns the process exit status.

    ``num_threads`` 1 spins a single-threaded executor, more a multi-threaded one with that many threads.
    """
    rclpy.init(args=args)
    executor: Executor = (
        SingleThreadedExecutor() if num_threads == 1 else MultiThreadedExecutor(num_threads=num_threads)
    )
    node: N | None = None
    status = 0
    try:
        node = make_node()
        executor.add_node(node)
        with shutdown_as_interruption():
            executor.spin()
    except startup_errors as err:
        get_logger(node_name).fatal(f"cannot start: {err}")
        status = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # A second Ctrl-C (or a supervisor's SIGINT after the terminal's) must not cut the clean-up short.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None and before_shutdown is not None:
            before_shutdown(node)
        executor.shutdown()
        time.sleep(EXECUTOR_DRAIN_S)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status
