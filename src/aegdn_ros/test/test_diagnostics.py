"""Rates, latencies, the per-kind throttled error log and the DiagnosticArray they make."""

from __future__ import annotations

import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from aegdn_ros.diagnostics import LatencyStats, Level, PipelineDiagnostics, RateMeter, ThrottledErrorLog

STAMP = Time(sec=5, nanosec=0)


def _values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def _status(array: DiagnosticArray, suffix: str) -> DiagnosticStatus:
    (status,) = [s for s in array.status if s.name.endswith(suffix)]
    return status


def test_the_rate_is_the_events_in_the_window_over_its_length() -> None:
    meter = RateMeter(window_s=2.0)
    for i in range(60):
        meter.tick(10.0 + i / 30.0)
    assert meter.rate_hz(12.0) == pytest.approx(30.0, abs=0.5)


def test_the_rate_falls_to_zero_when_events_stop() -> None:
    meter = RateMeter(window_s=1.0)
    meter.tick(0.0)
    meter.tick(0.5)
    assert meter.rate_hz(0.6) == 2.0
    assert meter.rate_hz(1.6) == 0.0


def test_a_rate_window_must_be_positive() -> None:
    with pytest.raises(ValueError, match="window_s must be positive"):
        RateMeter(window_s=0.0)


def test_latency_statistics_give_last_mean_and_max_in_milliseconds() -> None:
    stats = LatencyStats(samples=3)
    assert stats.summary_ms() == "n/a"
    for seconds in (0.100, 0.010, 0.020, 0.030):  # the first drops out of the window
        stats.add(seconds)
    assert stats.count == 3
    assert stats.summary_ms() == "last 30.0 / mean 20.0 / max 30.0 ms"


def test_latency_statistics_need_at_least_one_sample() -> None:
    with pytest.raises(ValueError, match="samples must be at least 1"):
        LatencyStats(samples=0)


def test_each_kind_of_error_is_logged_once_per_period_and_repeats_are_counted() -> None:
    log = ThrottledErrorLog(period_s=5.0)
    assert log.admit("depth image", 0.0) == (True, 0)
    assert log.admit("depth image", 1.0) == (False, 1)
    assert log.admit("depth image", 4.9) == (False, 2)
    assert log.admit("camera info", 2.0) == (True, 0)  # another kind is not held back
    assert log.admit("depth image", 5.0) == (True, 2)
    assert log.admit("depth image", 6.0) == (False, 1)


def test_a_zero_period_lets_every_line_through() -> None:
    log = ThrottledErrorLog(period_s=0.0)
    assert all(log.admit("frame", 1.0).emit for _ in range(3))


def test_a_negative_log_period_is_refused() -> None:
    with pytest.raises(ValueError, match="period_s must be non-negative"):
        ThrottledErrorLog(period_s=-1.0)


def test_the_report_has_an_input_and_a_detection_status_named_after_the_node() -> None:
    diagnostics = PipelineDiagnostics("/detector", hardware_id="detector", rate_window_s=1.0)
    report = diagnostics.report(STAMP, 0.0)
    assert report.header.stamp.sec == 5
    assert [s.name for s in report.status] == ["/detector: input", "/detector: detection"]
    assert all(s.hardware_id == "detector" for s in report.status)


def test_no_input_is_a_warning() -> None:
    diagnostics = PipelineDiagnostics("/detector", rate_window_s=1.0)
    status = _status(diagnostics.report(STAMP, 3.0), ": input")
    assert status.level == DiagnosticStatus.WARN
    assert status.message == "no input in the last 1 s"


def test_input_rates_and_counters_are_listed() -> None:
    diagnostics = PipelineDiagnostics("/detector", rate_window_s=1.0)
    for i in range(10):
        diagnostics.input_received("colour", 0.05 + i * 0.1)
    status = _status(diagnostics.report(STAMP, 1.0, {"frame sets skipped (newest wins)": 4}), ": input")
    assert status.level == DiagnosticStatus.OK
    assert _values(status)["colour rate (Hz)"] == "10.00"
    assert _values(status)["frame sets skipped (newest wins)"] == "4"


def test_processed_frames_show_their_latencies() -> None:
    diagnostics = PipelineDiagnostics("/detector")
    diagnostics.frame_processed(inference_s=0.02, processing_s=0.03, end_to_end_s=0.05, grasps=3)
    status = _status(diagnostics.report(STAMP, 1.0), ": detection")
    values = _values(status)
    assert status.level == DiagnosticStatus.OK
    assert values["inference latency"] == "last 20.0 / mean 20.0 / max 20.0 ms"
    assert values["end-to-end latency (stamp to publish)"].startswith("last 50.0")
    assert values["frames processed"] == "1"
    assert values["grasps in last frame"] == "3"


def test_a_problem_between_two_reports_is_shown_once_then_cleared_but_remembered() -> None:
    diagnostics = PipelineDiagnostics("/detector")
    diagnostics.problem("depth image", Level.ERROR, "unsupported encoding 'mono16'", now_s=1.0)
    diagnostics.frame_processed(0.01, 0.01, 0.01, grasps=1)  # a good frame follows before the report
    first = _status(diagnostics.report(STAMP, 2.0), ": detection")
    assert first.level == DiagnosticStatus.ERROR
    assert first.message == "[depth image] unsupported encoding 'mono16'"
    assert _values(first)["frames rejected"] == "1"
    second = _status(diagnostics.report(STAMP, 4.5), ": detection")
    assert second.level == DiagnosticStatus.OK
    assert _values(second)["last error"] == "[depth image] unsupported encoding 'mono16'"
    assert _values(second)["last error age (s)"] == "3.5"
    assert _values(second)["errors: depth image"] == "1"


def test_the_worst_problem_of_the_window_is_the_one_shown() -> None:
    diagnostics = PipelineDiagnostics("/detector")
    diagnostics.problem("camera info", Level.ERROR, "no CameraInfo yet", now_s=1.0)
    diagnostics.problem("grasp depth", Level.WARN, "1 of 5 grasps skipped", now_s=1.1, rejected_frame=False)
    status = _status(diagnostics.report(STAMP, 2.0), ": detection")
    assert status.level == DiagnosticStatus.ERROR
    assert status.message == "[camera info] no CameraInfo yet"
    assert _values(status)["frames rejected"] == "1"
    assert _values(status)["last error"] == "[grasp depth] 1 of 5 grasps skipped"


def test_levels_map_onto_the_diagnostic_status_bytes() -> None:
    assert Level.OK.as_status_level() == DiagnosticStatus.OK
    assert Level.WARN.as_status_level() == DiagnosticStatus.WARN
    assert Level.ERROR.as_status_level() == DiagnosticStatus.ERROR
