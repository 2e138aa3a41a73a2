"""stop_process: Ctrl-C first, a kill only for a child that ignores it."""

from __future__ import annotations

import signal
import subprocess
import sys

from aegdn_ros.processes import stop_process

READY = "ready"


def _child(on_sigint: str) -> subprocess.Popen:
    code = (
        "import signal, sys, time\n"
        f"signal.signal(signal.SIGINT, {on_sigint})\n"
        f"print({READY!r}, flush=True)\n"
        "time.sleep(60)\n"
    )
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None
    assert process.stdout.readline().strip() == READY
    return process


def test_a_child_that_handles_ctrl_c_exits_with_its_own_status() -> None:
    process = _child("lambda *_: sys.exit(3)")
    assert stop_process(process, timeout_s=10.0) == 3


def test_a_child_that_ignores_ctrl_c_is_killed_after_the_timeout() -> None:
    process = _child("lambda *_: print('interrupted, carrying on', flush=True)")
    assert stop_process(process, timeout_s=2.0) == -signal.SIGKILL
    assert process.stdout is not None
    assert process.stdout.read().strip() == "interrupted, carrying on", "the kill came without a Ctrl-C first"


def test_a_child_that_already_ended_keeps_its_status() -> None:
    process = subprocess.Popen([sys.executable, "-c", "raise SystemExit(4)"])
    process.wait()
    assert stop_process(process) == 4
