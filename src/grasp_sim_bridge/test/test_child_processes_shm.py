"""The node runner (trials, benchmark) removes the Fast DDS files its run left in /dev/shm, and only those."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from aegdn_ros.shm_cleanup import SHM_DIR
from grasp_sim_bridge.trials import ChildProcesses


@pytest.mark.skipif(not SHM_DIR.is_dir(), reason="no /dev/shm on this machine")
def test_stopping_the_run_removes_the_unused_fastdds_files_it_made_and_keeps_older_ones(tmp_path: Path) -> None:
    older = SHM_DIR / f"fastrtps_aegdn_test_older_{os.getpid()}"
    made = SHM_DIR / f"fastrtps_aegdn_test_made_{os.getpid()}"
    try:
        older.write_bytes(b"\0")
        children = ChildProcesses({"PATH": ""}, tmp_path)  # no fastdds on this PATH: the runner's own part alone
        made.write_bytes(b"\0")
        children.stop()
        assert not made.exists(), "a file the run left, used by no process, was kept"
        assert older.exists(), "a file from before the run was removed"
    finally:
        older.unlink(missing_ok=True)
        made.unlink(missing_ok=True)
