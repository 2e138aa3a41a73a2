"""``latency_benchmark``: a real detector process, frames from this one, figures that add up.

The figures themselves are not judged (shared machines); what is checked is that every paced frame set
comes back, that the soak's accounting is consistent, and that memory was sampled from the detector.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from aegdn_core.checkpoint import save_checkpoint
from aegdn_core.model import ModelConfig, build_model
from aegdn_ros import latency_benchmark
from aegdn_ros.latency_benchmark import (
    SOAK_LIMITS,
    LatencyConfig,
    LatencyResult,
    LatencyStats,
    SoakSlice,
    _node_pid,
    format_report,
    main,
    pose_latency_s,
    run_latency_benchmark,
    slice_soak,
    soak_slice_bounds,
    soak_verdicts,
)

TINY_MODEL = ModelConfig(modality="rgbd", dense_layers=2, input_size=96)
SOAK_SECONDS = 3.0


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("latency") / "tiny.safetensors"
    save_checkpoint(path, build_model(TINY_MODEL), TINY_MODEL)
    return path


@pytest.fixture(scope="module")
def result(tiny_weights: Path, tmp_path_factory: pytest.TempPathFactory) -> LatencyResult:
    config = LatencyConfig(
        weights=str(tiny_weights),
        forward_repeats=3,
        paced_frames=6,
        paced_period_s=0.3,
        soak_rate_hz=30.0,
        soak_seconds=SOAK_SECONDS,
    )
    log = tmp_path_factory.mktemp("latency_log") / "detector.log"
    return run_latency_benchmark(config, log)


@pytest.mark.slow
def test_every_paced_frame_set_comes_back_as_a_grasp_pose(result: LatencyResult) -> None:
    assert result.paced_sent == 6
    assert result.paced.answered == result.paced_sent
    assert 0.0 < result.paced.median_ms <= result.paced.p95_ms <= result.paced.max_ms


@pytest.mark.slow
def test_the_ratio_is_the_paced_median_over_the_forward_time_of_the_same_network(result: LatencyResult) -> None:
    assert result.input_size == TINY_MODEL.input_size
    assert result.forward_ms > 0.0
    assert result.paced_ratio_to_forward == pytest.approx(result.paced.median_ms / result.forward_ms)
    # The node's own timings came from its /diagnostics.
    assert set(result.node_timings) == {
        "inference latency",
        "processing latency",
        "end-to-end latency (stamp to publish)",
    }


@pytest.mark.slow
def test_the_soak_accounting_adds_up(result: LatencyResult) -> None:
    assert result.soak_sent >= 1  # how many a loaded machine manages is the benchmark's figure, not a test's
    assert 1 <= result.soak.answered <= result.soak_sent
    assert result.soak_first_half.answered + result.soak_second_half.answered == result.soak.answered
    assert result.soak_skipped_by_node >= 0
    assert result.soak.answered + result.soak_skipped_by_node <= result.soak_sent


@pytest.mark.slow
def test_the_detectors_memory_was_sampled_through_the_soak(result: LatencyResult) -> None:
    assert len(result.memory_mib) >= 3  # as the soak starts, as it ends, after it drained
    assert len(result.memory_sampled_at_s) == len(result.memory_mib)
    assert list(result.memory_sampled_at_s) == sorted(result.memory_sampled_at_s)
    assert result.memory_sampled_at_s[-1] > SOAK_SECONDS, "the last sample is taken after the soak drained"
    assert all(m > 50.0 for m in result.memory_mib), "a torch process holds more than 50 MiB"
    assert math.isfinite(result.memory_growth_mib)
    assert result.memory_growth_mib == result.memory_mib[-1] - result.soak_slices[0].rss_mib


@pytest.mark.slow
def test_a_short_soaks_slices_share_out_every_frame_set_and_answer(result: LatencyResult) -> None:
    slices = result.soak_slices
    assert [(s.start_s, s.end_s) for s in slices] == soak_slice_bounds(SOAK_SECONDS)
    assert sum(s.sent for s in slices) == result.soak_sent
    assert sum(s.latency.answered for s in slices) == result.soak.answered
    assert all(s.rss_mib in result.memory_mib for s in slices)


@pytest.mark.slow
def test_the_verdicts_are_those_of_the_runs_own_figures(result: LatencyResult) -> None:
    expected = soak_verdicts(
        result.soak_slices,
        result.memory_mib[-1],
        result.soak_sent,
        result.soak.answered,
        result.soak.median_ms,
        result.forward_ms,
    )
    assert [(v.name, v.limit, v.passed) for v in result.verdicts] == [(v.name, v.limit, v.passed) for v in expected]
    assert [v.value for v in result.verdicts] == pytest.approx([v.value for v in expected], nan_ok=True)
    listed = json.loads(json.dumps(asdict(result)))["verdicts"]
    assert [set(item) for item in listed] == [{"name", "value", "limit", "passed"}] * 4


@pytest.mark.slow
def test_the_report_names_each_phase(result: LatencyResult) -> None:
    report = format_report(result)
    for phrase in ("model forward", "paced (detector idle)", "soak at 30 Hz", "resident memory", "median / forward"):
        assert phrase in report
    assert "soak in 4 slices" in report
    assert sum(line.startswith("verdict ") for line in report.splitlines()) == 4
    assert json.loads(json.dumps(asdict(result)))["paced"]["answered"] == result.paced.answered


def test_unusable_settings_exit_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--soak-rate", "0"]) == 1
    assert capsys.readouterr().err.strip() == "latency_benchmark: soak_rate_hz must be positive, got 0.0"


def test_extra_detector_parameters_follow_the_benchmarks_own_so_they_win() -> None:
    from aegdn_ros.latency_benchmark import _detector_command

    command = _detector_command(LatencyConfig(detector_params=("qos_depth:=1", "quality_threshold:=0.5")))
    params = [command[i + 1] for i, item in enumerate(command) if item == "-p"]
    assert params[-2:] == ["qos_depth:=1", "quality_threshold:=0.5"]
    assert params.index("quality_threshold:=-1.0") < params.index("quality_threshold:=0.5")
    with pytest.raises(ValueError, match="NAME:=VALUE"):
        LatencyConfig(detector_params=("qos_depth=1",))


def test_the_detector_averages_over_the_symmetries_the_forward_was_timed_with() -> None:
    from aegdn_ros.latency_benchmark import _detector_command

    for symmetry in ("none", "dihedral"):
        params = [item for item in _detector_command(LatencyConfig(symmetry=symmetry)) if item.startswith("symmetry")]
        assert params == [f"symmetry:={symmetry}"]
    with pytest.raises(ValueError, match="unknown symmetry"):
        LatencyConfig(symmetry="mirrors")


def test_missing_weights_exit_with_one_line_before_any_detector_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.safetensors"
    assert main(["--weights", str(missing)]) == 1
    error = capsys.readouterr().err.strip()
    assert error.startswith("latency_benchmark: ")
    assert f"{missing} does not exist" in error
    assert "\n" not in error


def test_the_memory_is_read_from_the_node_not_from_a_ros2_run_wrapper_around_it() -> None:
    wrapper = subprocess.Popen(["bash", "-c", "sleep 30 & wait"])
    child = wrapper.pid
    try:
        deadline = time.monotonic() + 10.0
        while _node_pid(wrapper.pid) == wrapper.pid and time.monotonic() < deadline:
            time.sleep(0.05)
        child = _node_pid(wrapper.pid)
        assert child != wrapper.pid

        def program(pid: int) -> bytes:
            return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]

        # bash forks, then the child execs sleep: on a loaded machine the child may still read "bash" for a moment.
        while program(child) != b"sleep" and time.monotonic() < deadline + 10.0:
            time.sleep(0.05)
        assert program(child) == b"sleep"
        assert _node_pid(child) == child
    finally:
        if child != wrapper.pid:
            os.kill(child, signal.SIGKILL)
        wrapper.kill()
        wrapper.wait()


def test_latency_is_taken_from_the_middleware_reception_time_when_there_is_one() -> None:
    stamp_ns = 1_700_000_000_000_000_000
    # Received 40 ms after the stamp; the callback ran 300 ms after publishing (a busy executor).
    assert pose_latency_s(stamp_ns, stamp_ns + 40_000_000, sent_s=10.0, handled_s=10.3) == pytest.approx(0.040)
    assert pose_latency_s(stamp_ns, 0, sent_s=10.0, handled_s=10.3) == pytest.approx(0.300)


# The soak's slices and verdicts, on made-up samples.


def _stats_of(latencies_ms: list[float]) -> LatencyStats:
    return LatencyStats(len(latencies_ms), float(np.median(latencies_ms)), float(np.percentile(latencies_ms, 95)), 0.0)


def _slice(p95_ms: float, rss_mib: float, start_s: float = 0.0) -> SoakSlice:
    return SoakSlice(start_s, start_s + 60.0, 1800, LatencyStats(1800, p95_ms / 2, p95_ms, p95_ms), rss_mib)


def _verdicts(
    *,
    rss_growth_mib: float = 10.0,
    p95_increase: float = 0.0,
    answered: int = 30,
    median_to_forward: float = 1.5,
) -> dict[str, bool]:
    slices = [_slice(80.0, 500.0), _slice(90.0, 505.0, 60.0), _slice(80.0 * (1 + p95_increase), 508.0, 120.0)]
    forward_ms = 40.0
    verdicts = soak_verdicts(slices, 500.0 + rss_growth_mib, 30, answered, forward_ms * median_to_forward, forward_ms)
    return {v.name: v.passed for v in verdicts}


def test_a_long_soak_is_sliced_by_the_minute_and_keeps_a_last_partial_minute_of_30_s() -> None:
    assert soak_slice_bounds(600.0) == [(60.0 * i, 60.0 * (i + 1)) for i in range(10)]
    assert soak_slice_bounds(630.0)[-1] == (600.0, 630.0)
    assert soak_slice_bounds(629.0) == soak_slice_bounds(600.0)
    assert soak_slice_bounds(120.0) == [(0.0, 60.0), (60.0, 120.0)]


def test_a_soak_under_two_minutes_is_cut_in_quarters() -> None:
    assert soak_slice_bounds(20.0) == [(0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 20.0)]
    assert soak_slice_bounds(119.0)[-1] == (89.25, 119.0)
    with pytest.raises(ValueError, match="soak_seconds must be positive"):
        soak_slice_bounds(0.0)


def test_each_minute_counts_its_own_frame_sets_latencies_and_memory() -> None:
    rate_hz = 30
    sent_at_s = [i / rate_hz for i in range(150 * rate_hz)]
    # Minute 1 at 40 ms; minute 2 slower (40-139 ms) with every tenth set lost; the 30 s after: 60 ms.
    latencies_s: list[float | None] = []
    for i, at_s in enumerate(sent_at_s):
        if at_s < 60.0:
            latencies_s.append(0.040)
        elif at_s < 120.0:
            latencies_s.append(None if i % 10 == 0 else 0.040 + (i % 100) / 1000)
        else:
            latencies_s.append(0.060)
    memory = [(float(t), 400.0 + t) for t in range(0, 151, 1)] + [(152.3, 999.0)]

    slices = slice_soak(sent_at_s, latencies_s, memory, 150.0)

    assert [(s.start_s, s.end_s) for s in slices] == [(0.0, 60.0), (60.0, 120.0), (120.0, 150.0)]
    assert [s.sent for s in slices] == [1800, 1800, 900]
    assert [s.latency.answered for s in slices] == [1800, 1620, 900]
    assert slices[0].latency.median_ms == pytest.approx(40.0)
    second = [1000 * x for x in latencies_s[1800:3600] if x is not None]
    assert slices[1].latency.median_ms == pytest.approx(np.median(second))
    assert slices[1].latency.p95_ms == pytest.approx(np.percentile(second, 95))
    assert slices[2].latency.p95_ms == pytest.approx(60.0)
    assert [s.rss_mib for s in slices] == [460.0, 520.0, 550.0], "the sample nearest each slice's end"


def test_frame_sets_after_the_last_reported_minute_belong_to_no_slice() -> None:
    sent_at_s = [float(t) for t in range(610)]
    slices = slice_soak(sent_at_s, [0.05] * 610, [(0.0, 500.0)], 610.0)
    assert len(slices) == 10
    assert sum(s.sent for s in slices) == 600
    with pytest.raises(ValueError, match="2 send times but 1 latencies"):
        slice_soak([0.0, 1.0], [0.05], [], 10.0)


def test_a_slice_without_answers_or_memory_samples_has_nan_figures() -> None:
    (first, *_) = slice_soak([0.1, 0.2], [None, None], [], 4.0)
    assert first.sent == 2
    assert first.latency.answered == 0
    assert math.isnan(first.latency.p95_ms)
    assert math.isnan(first.rss_mib)


def test_memory_growing_60_mib_after_the_first_minute_fails_and_40_passes() -> None:
    assert not _verdicts(rss_growth_mib=60.0)["rss_growth_mib"]
    assert _verdicts(rss_growth_mib=40.0)["rss_growth_mib"]
    assert not _verdicts(rss_growth_mib=SOAK_LIMITS.max_rss_growth_mib)["rss_growth_mib"], "the limit is strict"


def test_a_last_minute_p95_25_percent_worse_than_the_first_fails_and_15_percent_passes() -> None:
    assert not _verdicts(p95_increase=0.25)["p95_last_over_first"]
    assert _verdicts(p95_increase=0.15)["p95_last_over_first"]
    assert _verdicts(p95_increase=-0.5)["p95_last_over_first"], "getting faster is no failure"


def test_25_of_30_answered_passes_and_24_fails() -> None:
    assert _verdicts(answered=25)["answered_share"]
    assert not _verdicts(answered=24)["answered_share"]


def test_a_median_over_twice_the_forward_fails() -> None:
    assert not _verdicts(median_to_forward=2.1)["median_over_forward"]
    assert _verdicts(median_to_forward=1.9)["median_over_forward"]


def test_other_verdicts_stay_independent_of_a_failing_one() -> None:
    assert _verdicts(rss_growth_mib=60.0) == {
        "rss_growth_mib": False,
        "p95_last_over_first": True,
        "answered_share": True,
        "median_over_forward": True,
    }


def test_a_figure_that_cannot_be_measured_fails_its_verdict() -> None:
    no_answers = SoakSlice(0.0, 5.0, 150, LatencyStats(0, math.nan, math.nan, math.nan), math.nan)
    verdicts = soak_verdicts([no_answers], 500.0, 0, 0, math.nan, 40.0)
    assert [v.passed for v in verdicts] == [False] * 4
    with pytest.raises(ValueError, match="at least one slice"):
        soak_verdicts([], 500.0, 30, 30, 50.0, 40.0)


def _made_up_result(rss_growth_mib: float) -> LatencyResult:
    slices = (_slice(80.0, 500.0), _slice(82.0, 505.0, 60.0))
    last_rss_mib = 500.0 + rss_growth_mib
    soak = _stats_of([40.0, 50.0, 60.0])
    verdicts = soak_verdicts(slices, last_rss_mib, 3, soak.answered, soak.median_ms, 40.0)
    return LatencyResult(
        weights="made-up.safetensors",
        backend="eager",
        precision="fp32",
        symmetry="none",
        input_size=96,
        image_size=(640, 480),
        threads=2,
        forward_ms=40.0,
        paced=soak,
        paced_sent=3,
        paced_ratio_to_forward=1.25,
        soak_rate_hz=30.0,
        soak_sent=3,
        soak=soak,
        soak_first_half=soak,
        soak_second_half=soak,
        soak_skipped_by_node=0,
        node_timings={},
        soak_slices=slices,
        memory_mib=(500.0, 505.0, last_rss_mib),
        memory_sampled_at_s=(0.0, 60.0, 122.0),
        memory_growth_mib=rss_growth_mib,
        verdicts=verdicts,
    )


@pytest.mark.parametrize(("growth_mib", "check", "status"), [(60.0, True, 1), (60.0, False, 0), (10.0, True, 0)])
def test_only_check_turns_a_failed_verdict_into_exit_status_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], growth_mib: float, check: bool, status: int
) -> None:
    monkeypatch.setattr(latency_benchmark, "run_latency_benchmark", lambda config, log: _made_up_result(growth_mib))
    assert main(["--json", *(["--check"] if check else [])]) == status
    out, err = capsys.readouterr()
    verdicts = {item["name"]: item for item in json.loads(out)["verdicts"]}
    assert verdicts["rss_growth_mib"] == {
        "name": "rss_growth_mib",
        "value": growth_mib,
        "limit": SOAK_LIMITS.max_rss_growth_mib,
        "passed": growth_mib < SOAK_LIMITS.max_rss_growth_mib,
    }
    assert err == ("latency_benchmark: failed verdicts: rss_growth_mib\n" if status else "")


def test_the_report_tabulates_each_minute_and_says_which_verdict_failed() -> None:
    lines = format_report(_made_up_result(60.0)).splitlines()
    table = lines.index(next(line for line in lines if line.startswith("soak by minute")))
    assert lines[table + 1].split()[:3] == ["0-60", "s", "1800"]
    assert lines[table + 2].split()[:3] == ["60-120", "s", "1800"]
    failed = [line for line in lines if line.startswith("verdict ") and "FAIL" in line]
    assert len(failed) == 1
    assert failed[0].split()[1] == "rss_growth_mib"
    assert "+60.0 MiB" in failed[0]
