"""The suite's own clean-up of Fast DDS shared memory (aegdn_ros.pytest_plugin)."""

from __future__ import annotations

import mmap
import os
import tempfile
from pathlib import Path

from aegdn_ros.pytest_plugin import shm_names_in_use, stale_fastdds_files

SHM_DIR = Path("/dev/shm")


def test_only_the_sessions_own_unused_files_are_stale() -> None:
    before = {"fastrtps_port7000", "sem.fastrtps_port7000_mutex"}
    now = before | {"fastrtps_port7001", "sem.fastrtps_port7001_mutex", "fastrtps_port7002", "fastrtps_port7002_el"}
    in_use = {"fastrtps_port7002", "fastrtps_port7002_el", "fastrtps_port7000"}
    assert stale_fastdds_files(now, before, in_use) == {"fastrtps_port7001", "sem.fastrtps_port7001_mutex"}


def test_a_file_this_process_maps_is_in_use_and_one_it_closed_is_not() -> None:
    shm_dir = SHM_DIR if SHM_DIR.is_dir() else Path(tempfile.gettempdir())
    mapped = shm_dir / f"aegdn_test_mapped_{os.getpid()}"
    closed = shm_dir / f"aegdn_test_closed_{os.getpid()}"
    try:
        mapped.write_bytes(b"\0" * mmap.PAGESIZE)
        closed.write_bytes(b"\0" * mmap.PAGESIZE)
        with mapped.open("r+b") as handle:
            view = mmap.mmap(handle.fileno(), mmap.PAGESIZE)
        try:
            names = shm_names_in_use(shm_dir)
        finally:
            view.close()
        assert mapped.name in names
        assert closed.name not in names
    finally:
        mapped.unlink(missing_ok=True)
        closed.unlink(missing_ok=True)
