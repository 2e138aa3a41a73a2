"""``backend: auto``: only agreeing candidates win, the fastest of them, and the choice is cached per machine."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pytest
import torch

from aegdn_core import backend_choice, backends
from aegdn_core.backend_choice import (
    BACKEND_CHOICES,
    PRECISION_CHOICES,
    choose_backend,
    default_cache_path,
    prepare_backend,
    weights_digest,
)
from aegdn_core.backends import BACKENDS, PRECISIONS, CpuDescription, ModelBackend, cpu_description, make_backend
from aegdn_core.model import ModelConfig, build_model

INPUT_PX = 36
SHAPE = (4, INPUT_PX, INPUT_PX)
FP32_PATHS = (("eager", "fp32"), ("folded", "fp32"), ("fused", "fp32"))


def _model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_model(ModelConfig(dense_layers=2, input_size=INPUT_PX)).eval()


@pytest.fixture
def fp32_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """The three fp32 paths that need no compiler: quick to build, exact, so all of them agree."""
    monkeypatch.setattr(backend_choice, "available_backends", lambda device: FP32_PATHS)


@pytest.fixture
def medians(monkeypatch: pytest.MonkeyPatch) -> dict[str, float]:
    """Timing replaced by given medians, so which path is fastest is decided by the test, not the machine."""
    given: dict[str, float] = {"eager-fp32": 30.0, "folded-fp32": 20.0, "fused-fp32": 10.0}

    def timed(calls: dict[str, Any], warmup: int, repeats: int) -> dict[str, float]:
        for call in calls.values():
            call()  # each agreeing candidate still runs the detector's batch
        return {name: given[name] for name in calls}

    monkeypatch.setattr(backend_choice, "_timed_ms", timed)
    return given


class _MovedPeak(ModelBackend):
    """A backend whose quality peak sits in a corner: its top-1 grasp never matches eager's."""

    def __call__(self, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
        quality, cos2, sin2, width = super().__call__(batch)
        moved = torch.zeros_like(quality)
        moved[..., 1, 1] = 100.0
        return moved, cos2, sin2, width


def test_the_choice_lists_are_auto_and_every_kind() -> None:
    assert ("auto", *BACKENDS) == BACKEND_CHOICES
    assert ("auto", *PRECISIONS) == PRECISION_CHOICES


@pytest.mark.usefixtures("fp32_only")
def test_auto_picks_the_fastest_agreeing_path_and_records_every_candidate(
    tmp_path: Path, medians: dict[str, float]
) -> None:
    runner, record = choose_backend(_model(), example_shape=SHAPE, cache_path=tmp_path / "c.json", scenes=3)
    assert runner.name == record.name == "fused-fp32"
    assert [c.name for c in record.candidates] == ["eager-fp32", "folded-fp32", "fused-fp32"]
    assert all(c.agrees and c.median_ms == medians[c.name] for c in record.candidates)
    assert not record.from_cache


@pytest.mark.usefixtures("fp32_only", "medians")
def test_a_faster_path_that_moves_the_top1_grasp_is_never_chosen(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def making(model: torch.nn.Module, backend: str, precision: str, device: Any, **kwargs: Any) -> ModelBackend:
        built = make_backend(model, backend, precision, device, **kwargs)  # type: ignore[arg-type]
        if backend != "fused":
            return built
        return _MovedPeak(built._module, built.backend, built.precision, built.device, channels_last=True)

    monkeypatch.setattr(backend_choice, "make_backend", making)
    runner, record = choose_backend(_model(), example_shape=SHAPE, cache_path=tmp_path / "c.json", scenes=3)
    fused = next(c for c in record.candidates if c.name == "fused-fp32")
    assert not fused.agrees
    assert fused.median_ms is None
    assert "top-1 agreement 0%" in fused.reason
    assert runner.name == "folded-fp32"  # the fastest of those that agree


@pytest.mark.usefixtures("fp32_only", "medians")
def test_a_candidate_that_fails_is_out_with_its_reason(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def making(model: torch.nn.Module, backend: str, precision: str, device: Any, **kwargs: Any) -> ModelBackend:
        if backend == "fused":
            raise RuntimeError("inductor assertion")
        return make_backend(model, backend, precision, device, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(backend_choice, "make_backend", making)
    runner, record = choose_backend(_model(), example_shape=SHAPE, cache_path=tmp_path / "c.json", scenes=2)
    fused = next(c for c in record.candidates if c.name == "fused-fp32")
    assert fused.reason == "failed: RuntimeError: inductor assertion"
    assert runner.name == "folded-fp32"


def test_without_a_compiler_compiled_is_no_candidate(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(backends.shutil, "which", lambda name: None)
    kinds = {kind for kind, _ in backend_choice._candidates("auto", "fp32", torch.device("cpu"))}
    assert kinds == {"eager", "folded", "fused"}


def test_an_explicit_backend_narrows_auto_to_its_precisions() -> None:
    pairs = backend_choice._candidates("fused", "auto", torch.device("cpu"))
    assert pairs
    assert {kind for kind, _ in pairs} == {"fused"}


@pytest.mark.usefixtures("fp32_only", "medians")
def test_a_second_start_takes_the_cached_choice_without_measuring(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "c.json"
    choose_backend(_model(), example_shape=SHAPE, cache_path=cache, scenes=2)
    monkeypatch.setattr(backend_choice, "_measure", lambda *args: pytest.fail("measured again"))
    runner, record = choose_backend(_model(), example_shape=SHAPE, cache_path=cache, scenes=2)
    assert record.from_cache
    assert runner.name == "fused-fp32"
    assert record.candidates[0].median_ms == 30.0


@pytest.mark.usefixtures("fp32_only", "medians")
@pytest.mark.parametrize("change", ["cpu", "torch", "weights", "symmetry", "threads"])
def test_another_cpu_torch_checkpoint_symmetry_or_thread_count_measures_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: str
) -> None:
    cache = tmp_path / "c.json"
    choose_backend(_model(), example_shape=SHAPE, cache_path=cache, scenes=2)
    model, symmetry = _model(), "none"
    if change == "cpu":
        other = CpuDescription("Another CPU", ("avx2",), "AVX2")
        monkeypatch.setattr(backend_choice, "cpu_description", lambda: other)
    elif change == "torch":
        monkeypatch.setattr(torch, "__version__", "9.9.9")
    elif change == "weights":
        model = _model(seed=1)
    elif change == "symmetry":
        symmetry = "rotations"
    else:
        monkeypatch.setattr(torch, "get_num_threads", lambda: 64)
    _, record = choose_backend(model, example_shape=SHAPE, cache_path=cache, scenes=2, symmetry=symmetry)  # type: ignore[arg-type]
    assert not record.from_cache
    assert len(json.loads(cache.read_text())["choices"]) == 2


@pytest.mark.usefixtures("fp32_only", "medians")
def test_a_damaged_cache_is_measured_again_and_rewritten(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cache = tmp_path / "c.json"
    cache.write_text("{not json")
    with caplog.at_level(logging.WARNING, logger="aegdn_core.backend_choice"):
        _, record = choose_backend(_model(), example_shape=SHAPE, cache_path=cache, scenes=2)
    assert "ignoring the backend cache" in caplog.text
    assert not record.from_cache
    assert json.loads(cache.read_text())["format"] == 1


@pytest.mark.usefixtures("fp32_only", "medians")
def test_an_unwritable_cache_still_gives_a_backend(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with caplog.at_level(logging.WARNING, logger="aegdn_core.backend_choice"):
        runner, _ = choose_backend(_model(), example_shape=SHAPE, cache_path=blocker / "c.json", scenes=2)
    assert runner.name == "fused-fp32"
    assert "could not write the backend cache" in caplog.text


@pytest.mark.usefixtures("fp32_only")
def test_with_real_timing_the_choice_is_an_agreeing_fp32_path(tmp_path: Path) -> None:
    runner, record = choose_backend(
        _model(), example_shape=SHAPE, cache_path=tmp_path / "c.json", scenes=3, warmup=1, repeats=2
    )
    assert all(c.agrees and c.median_ms is not None and c.median_ms > 0 for c in record.candidates)
    fastest = min(record.candidates, key=lambda c: c.median_ms or 0.0)
    assert runner.name == fastest.name
    assert record.name in record.summary()
    assert "measured" in record.summary()


def test_explicit_choices_measure_nothing_and_unknown_ones_are_refused() -> None:
    runner, record = prepare_backend(_model(), "folded", "fp32", "cpu", example_shape=SHAPE)
    assert runner.name == "folded-fp32"
    assert record is None
    with pytest.raises(ValueError, match="backend must be one of"):
        prepare_backend(_model(), "turbo", "fp32", "cpu", example_shape=SHAPE)  # type: ignore[arg-type]


def test_the_weights_digest_follows_the_values() -> None:
    assert weights_digest(_model(0)) == weights_digest(_model(0)) != weights_digest(_model(1))


def test_the_cache_path_honours_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("AEGDN_CACHE_DIR", str(tmp_path))
    assert default_cache_path() == tmp_path / "backend_choice.json"
    monkeypatch.delenv("AEGDN_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_path() == tmp_path / "xdg" / "aegdn" / "backend_choice.json"


def test_the_cpu_description_reads_the_model_and_the_speed_flags(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu sse2 avx2 fma bmi2\n")
    description = cpu_description(cpuinfo)
    assert description.model == "AMD EPYC 7B13"
    assert description.flags == ("avx2", "fma")
