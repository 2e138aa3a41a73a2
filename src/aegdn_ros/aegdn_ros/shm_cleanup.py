"""Removing the Fast DDS shared-memory files that a run's processes leave in /dev/shm.

``fastdds shm clean`` removes the segments of dead participants, but keeps a port whose ``_el`` lock file is
gone: it can then not tell a dead port from a live one. After it, the files that appeared since a run began
and that no process maps or holds open any more are removed too. Used by the test suite's plugin and by
every command that starts nodes (``trials``, ``benchmark``). ROS-free and cheap to import.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path

__all__ = ["FASTDDS_PREFIXES", "clean_fastdds_shm", "fastdds_shm_files", "shm_names_in_use", "stale_fastdds_files"]

SHM_DIR = Path("/dev/shm")
FASTDDS_PREFIXES = ("fastrtps_", "fast_datasharing", "sem.fastrtps_")
"""Fast DDS's segments and ports, their lock files, and the named semaphores of the ports."""
SHM_CLEAN_TIMEOUT_S = 30.0


def fastdds_shm_files(shm_dir: Path = SHM_DIR) -> set[str]:
    """The names of the Fast DDS files in ``shm_dir`` now."""
    if not shm_dir.is_dir():
        return set()
    return {p.name for p in shm_dir.iterdir() if p.name.startswith(FASTDDS_PREFIXES)}


def shm_names_in_use(shm_dir: Path = SHM_DIR, proc: Path = Path("/proc")) -> set[str]:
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
    """The Fast DDS files made since ``before`` was taken that no process uses any more."""
    return now - before - in_use


def clean_fastdds_shm(before: set[str], env: Mapping[str, str] | None = None, shm_dir: Path = SHM_DIR) -> set[str]:
    """``fastdds shm clean`` (when on ``env``'s PATH), then remove the stale files made since ``before``.

    Returns the names this call removed itself. Files of other users are left alone (not ours to remove).
    """
    if fastdds_shm_files(shm_dir) - before:
        fastdds = shutil.which("fastdds", path=(env or os.environ).get("PATH"))
        if fastdds is not None:
            subprocess.run(
                [fastdds, "shm", "clean"], check=False, capture_output=True, timeout=SHM_CLEAN_TIMEOUT_S,
                env=None if env is None else dict(env),
            )  # fmt: skip
    removed: set[str] = set()
    for name in stale_fastdds_files(fastdds_shm_files(shm_dir), before, shm_names_in_use(shm_dir)):
        try:
            (shm_dir / name).unlink(missing_ok=True)
        except OSError:
            continue
        removed.add(name)
    return removed
