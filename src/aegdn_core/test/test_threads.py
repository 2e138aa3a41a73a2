"""Tests of how the OpenMP wait policy is described and requested (before torch starts OpenMP)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from aegdn_core.threads import SPIN_COUNT, describe_openmp_wait, request_openmp_wait


def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    return subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True, timeout=120, check=True
    )


@pytest.mark.parametrize(
    ("environ", "described"),
    [
        ({}, "default"),
        ({"OMP_WAIT_POLICY": "PASSIVE"}, "passive"),
        ({"OMP_WAIT_POLICY": "active"}, "active"),
        ({"GOMP_SPINCOUNT": "0"}, "passive"),
        ({"GOMP_SPINCOUNT": "10000", "OMP_WAIT_POLICY": "PASSIVE"}, "spin 10000"),  # libgomp: the count wins
    ],
)
def test_description_follows_libgomp_precedence(environ: dict[str, str], described: str) -> None:
    assert describe_openmp_wait(environ) == described


def test_a_request_before_torch_sets_the_spin_count() -> None:
    probe = (
        "import json, os, sys\n"
        "from aegdn_core.threads import request_openmp_wait\n"
        "answers = [request_openmp_wait('spin'), os.environ.get('GOMP_SPINCOUNT'),\n"
        "           request_openmp_wait('passive'), os.environ.get('GOMP_SPINCOUNT'), 'torch' in sys.modules]\n"
        "print(json.dumps(answers))\n"
    )
    assert json.loads(_python(probe, OMP_WAIT_POLICY="PASSIVE").stdout) == [None, str(SPIN_COUNT), None, "0", False]


def test_a_request_after_torch_is_refused_and_leaves_the_environment_true() -> None:
    probe = (
        "import json, os, torch\n"
        "from aegdn_core.threads import request_openmp_wait\n"
        "print(json.dumps([request_openmp_wait('spin'), os.environ.get('GOMP_SPINCOUNT')]))\n"
    )
    reason, spin_count = json.loads(_python(probe, OMP_WAIT_POLICY="PASSIVE").stdout)
    assert "already imported" in reason
    assert "passive" in reason
    assert spin_count is None


def test_inherit_changes_nothing_and_unknown_policies_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GOMP_SPINCOUNT", "123")
    assert request_openmp_wait("inherit") is None
    assert os.environ["GOMP_SPINCOUNT"] == "123"
    with pytest.raises(ValueError, match="wait policy"):
        request_openmp_wait("busy")  # type: ignore[arg-type]


@pytest.mark.parametrize(("policy", "described"), [("passive", "passive"), ("spin", f"spin {SPIN_COUNT}")])
def test_benchmark_command_runs_under_the_wait_it_was_asked_for(policy: str, described: str) -> None:
    tiny = (
        "--no-peers --runtimes none --input-size 24 --dense-layers 1 --repeats 1 --warmup 0 --scenes 1 "
        "--backends fused-fp32"
    )
    code = (
        "import sys\nfrom aegdn_core.cli import main\n"
        f"sys.exit(main(['benchmark', '--json', '--omp-wait', '{policy}', *{tiny.split()!r}]))\n"
    )
    result = _python(code, OMP_WAIT_POLICY="PASSIVE" if policy == "spin" else "ACTIVE")
    assert json.loads(result.stdout)["environment"]["omp_wait"] == described
