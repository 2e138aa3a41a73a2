"""Pytest plugin loaded by every test run of the workspace (``-p aegdn_ros.pytest_plugin``).

It refuses to run without loopback-only DDS discovery, gives each session its own ROS log folder, and
removes the Fast DDS shared-memory files that the session's processes leave behind.
Importing it must stay cheap and ROS-free: the core's tests load it too.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

from aegdn_ros.shm_cleanup import clean_fastdds_shm, fastdds_shm_files

__all__ = ["REQUIRED_DISCOVERY_RANGE", "pytest_sessionfinish", "pytest_sessionstart"]

REQUIRED_DISCOVERY_RANGE = "LOCALHOST"


def pytest_sessionstart(session: pytest.Session) -> None:
    """Abort the whole run when DDS could multicast off the machine."""
    discovery_range = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    if discovery_range != REQUIRED_DISCOVERY_RANGE:
        raise pytest.UsageError(
            "refusing to run: ROS_AUTOMATIC_DISCOVERY_RANGE must be LOCALHOST "
            f"(it is {discovery_range!r}); source scripts/env.sh or run scripts/test.sh"
        )
    if "ROS_LOG_DIR" not in os.environ:
        os.environ["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="aegdn-test-roslog-")
        session.config.stash[_own_log_dir_key] = os.environ["ROS_LOG_DIR"]
    session.config.stash[_shm_before_key] = fastdds_shm_files()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Let Fast DDS remove the segments of dead participants; then our own leftovers."""
    clean_fastdds_shm(session.config.stash.get(_shm_before_key, set()))
    own_log_dir = session.config.stash.get(_own_log_dir_key, None)
    if own_log_dir is not None and exitstatus == pytest.ExitCode.OK:
        # Logs of a green run help no one; a red run's stay for the post-mortem.
        shutil.rmtree(own_log_dir, ignore_errors=True)


_shm_before_key = pytest.StashKey[set]()
_own_log_dir_key = pytest.StashKey[str]()
