"""Stopping a node that runs as a child process, the way a terminal's Ctrl-C would.

Written here because ``launch`` (which does this for ROS installs) is not available from the package registry.
"""

from __future__ import annotations

import signal
import subprocess

__all__ = ["DEFAULT_STOP_TIMEOUT_S", "stop_process"]

DEFAULT_STOP_TIMEOUT_S = 15.0


def stop_process(process: subprocess.Popen, timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> int:
    """SIGINT ``process`` if it still runs, SIGKILL it after ``timeout_s``; its exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=timeout_s)
    return process.returncode
