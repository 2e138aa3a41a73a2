"""Pytest plugin loaded by every test run of the workspace (``-p aegdn_ros.pytest_plugin``).

It refuses to run without loopback-only DDS discovery, gives each session its own ROS log folder, and
removes the Fast DDS shared-memory files that the session's processes leave behind.
Importing it must stay cheap and ROS-free: the core's tests load it too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

__all__ = [
    "REQUIRED_DISCOVERY_RANGE",
    "pytest_sessionfinish",
    "pytest_sessionstart",
    "shm_names_in_use",
    "stale_fastdds_files",
]

REQUIRED_DISCOVERY_RANGE = "LOCALHOST"
_SHM_DIR = Path("/dev/shm")


_FASTDDS_PREFIXES = ("fastrtps_", "fast_datasharing", "sem.fastrtps_")
"""Fast DDS's segments and ports, their lock files, and the named semaphores of the ports."""


def _fastdds_shm_files(shm_dir: Path = _SHM_DIR) -> set[str]:
    if not shm_dir.is_dir():
        return set()
    return {p.name for p in shm_dir.iterdir() if p.name.startswith(_FASTDDS_PREFIXES)}


def shm_names_in_use(shm_dir: Path = _SHM_DIR, proc: Path = Path("/proc")) -> set[str]:
    """Names of the files in ``shm_dir`` that some process has mapped or open (all processes /proc lets us read)."""
    prefix = f"{shm_dir}/"
    names: set[str] = set()
    for process in proc.iterdir():
        if not process.name.isdigit():
            continue
        try:
            for line in (process / "maps").read_text().splitlines():
                _, found, rest = line.partition(prefix)
                if found:
                    names.add(rest.split(" ")[0])
            for descriptor in (process / "fd").iterdir():
                target = os.readlink(descriptor)
                if target.startswith(prefix):
                    names.add(target[len(prefix) :].split(" ")[0])
        except OSError:  # the process ended meanwhile, or is not ours to read
            continue
    return names


def stale_fastdds_files(now: set[str], before: set[str], in_use: set[str]) -> set[str]:
    """The Fast DDS files this session made that no process uses any more: what ``fastdds shm clean`` leaves when a
    port has lost its ``_el`` lock file (it then cannot tell a dead port from a live one, and keeps it)."""
    return now - before - in_use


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
    session.config.stash[_shm_before_key] = _fastdds_shm_files()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Let Fast DDS remove the segments of dead participants; then our own leftovers."""
    before = session.config.stash.get(_shm_before_key, set())
    fastdds = shutil.which("fastdds")
    if fastdds and _fastdds_shm_files() - before:
        subprocess.run([fastdds, "shm", "clean"], check=False, capture_output=True, timeout=30)
    for name in stale_fastdds_files(_fastdds_shm_files(), before, shm_names_in_use()):
        try:
            (_SHM_DIR / name).unlink(missing_ok=True)
        except OSError:  # another user's: not ours to remove
            continue
    own_log_dir = session.config.stash.get(_own_log_dir_key, None)
    if own_log_dir is not None and exitstatus == pytest.ExitCode.OK:
        # Logs of a green run help no one; a red run's stay for the post-mortem.
        shutil.rmtree(own_log_dir, ignore_errors=True)


_shm_before_key = pytest.StashKey[set]()
_own_log_dir_key = pytest.StashKey[str]()
