"""Tests of ``aegdn export``: the ONNX file runs in onnxruntime like eager fp32, says how to feed it, and a
file that disagrees, a missing package or bad weights end the command with status 2 and no file."""

from __future__ import annotations

import contextlib
import hashlib
import io
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnxruntime
import pytest
import torch
from torch import Tensor, nn

from aegdn_core import export
from aegdn_core.checkpoint import save_checkpoint
from aegdn_core.cli import main
from aegdn_core.model import ModelConfig, build_model

TRAINED_SIZE_PX = 36
EXPORT_SIZE_PX = 48
CHECK_SCENES = 4
CHECKPOINT_METADATA = {"input_metres_per_px": "0.0025", "crop_size_px": "360"}
QUALITY_PERTURBATION = 0.5


class Exported(NamedTuple):
    weights: Path
    path: Path
    status: int
    stdout: str


def _tiny_model(input_size: int) -> nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return build_model(ModelConfig(dense_layers=2, input_size=input_size)).eval()


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    model = _tiny_model(TRAINED_SIZE_PX)
    save_checkpoint(path, model, model.config, CHECKPOINT_METADATA)
    return path


@pytest.fixture(scope="module")
def exported(tiny_weights: Path, tmp_path_factory: pytest.TempPathFactory) -> Exported:
    """One export (rebuilt at another input side) shared by the tests that read the file."""
    out = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        status = main(
            [
                "export",
                "--weights", str(tiny_weights),
                "--out", str(out),
                "--input-size", str(EXPORT_SIZE_PX),
                "--check-scenes", str(CHECK_SCENES),
            ]
        )  # fmt: skip
    return Exported(tiny_weights, out, status, stdout.getvalue())


def _session(path: Path) -> onnxruntime.InferenceSession:
    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _run_export(weights: Path, out: Path, *extra: str) -> int:
    return main(["export", "--weights", str(weights), "--out", str(out), "--check-scenes", "3", *extra])


def _stderr_lines(capsys: pytest.CaptureFixture[str]) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_exported_file_runs_batches_of_1_and_3_like_eager_fp32(exported: Exported) -> None:
    assert exported.status == 0
    session = _session(exported.path)
    (model_input,) = session.get_inputs()
    assert model_input.name == "input"
    assert model_input.shape[1:] == [4, EXPORT_SIZE_PX, EXPORT_SIZE_PX]
    assert isinstance(model_input.shape[0], str)  # a named, dynamic batch dimension
    assert [output.name for output in session.get_outputs()] == ["quality", "cos2", "sin2", "width"]
    eager = _tiny_model(EXPORT_SIZE_PX)
    generator = torch.Generator().manual_seed(1)
    for batch_size in (1, 3):
        batch = torch.randn(batch_size, 4, EXPORT_SIZE_PX, EXPORT_SIZE_PX, generator=generator)
        with torch.inference_mode():
            expected = [m.numpy() for m in eager(batch)]
        produced = session.run(None, {"input": batch.numpy()})
        for reference, candidate in zip(expected, produced, strict=True):
            assert candidate.shape == (batch_size, 1, EXPORT_SIZE_PX, EXPORT_SIZE_PX)
            assert np.abs(candidate - reference).max() <= 1e-4


def test_metadata_says_how_to_feed_the_model_and_where_it_came_from(exported: Exported) -> None:
    metadata = _session(exported.path).get_modelmeta().custom_metadata_map
    assert metadata["modality"] == "rgbd"
    assert metadata["channel_order"] == "depth,R,G,B"
    assert metadata["input_size_px"] == str(EXPORT_SIZE_PX)
    assert metadata["trained_input_size_px"] == str(TRAINED_SIZE_PX)
    assert metadata["input_metres_per_px"] == CHECKPOINT_METADATA["input_metres_per_px"]
    assert metadata["trained_crop_px"] == CHECKPOINT_METADATA["crop_size_px"]
    assert metadata["weights_file"] == exported.weights.name
    assert metadata["weights_sha256"] == hashlib.sha256(exported.weights.read_bytes()).hexdigest()
    assert "metric_crop_side_px" in metadata["input_crop"]
    for key in ("input_normalisation", "input_layout", "outputs"):
        assert metadata[key]
    for name in ("quality", "cos2", "sin2", "width"):
        assert metadata[f"output_{name}"]
    assert "150" in metadata["output_width"]


def test_command_prints_what_it_wrote_and_the_check_figures(exported: Exported) -> None:
    lines = exported.stdout.strip().splitlines()
    assert len(lines) == 3
    assert str(exported.path) in lines[0]
    assert "max abs error" in lines[1]
    assert f"top-1 agreement {CHECK_SCENES}/{CHECK_SCENES}" in lines[2]
    assert "mean abs error" in lines[2]


def test_a_file_that_disagrees_with_eager_fp32_is_deleted_and_the_command_exits_2(
    tiny_weights: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real_runner = export.onnx_runner

    def perturbed_runner(runtime: object, path: Path) -> Callable[[Tensor], tuple[Tensor, ...]]:
        run = real_runner(runtime, path)

        def run_with_wrong_quality(batch: Tensor) -> tuple[Tensor, ...]:
            quality, *others = run(batch)
            return (quality + QUALITY_PERTURBATION, *others)

        return run_with_wrong_quality

    monkeypatch.setattr(export, "onnx_runner", perturbed_runner)
    out = tmp_path / "wrong.onnx"
    assert _run_export(tiny_weights, out) == 2
    lines = _stderr_lines(capsys)
    assert len(lines) == 1
    assert "does not match eager fp32" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_a_missing_onnxruntime_is_named_with_its_install_command(
    tiny_weights: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # makes `import onnxruntime` fail
    assert _run_export(tiny_weights, tmp_path / "model.onnx") == 2
    lines = _stderr_lines(capsys)
    assert len(lines) == 1
    assert "onnxruntime" in lines[0]
    assert "scripts/setup.sh" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_weights_that_cannot_be_used_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    weights = tmp_path / "damaged.safetensors"
    weights.write_bytes(b"not a checkpoint at all")
    assert _run_export(weights, tmp_path / "model.onnx") == 2
    lines = _stderr_lines(capsys)
    assert len(lines) == 1
    assert str(weights) in lines[0]
    assert not (tmp_path / "model.onnx").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--check-scenes", "0"), "check scenes"),
        (("--input-size", "50"), "multiple of 12"),
        (("--opset", "0"), "opset"),
    ],
)
def test_invalid_settings_exit_2_with_one_line(
    tiny_weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: tuple[str, ...], message: str
) -> None:
    assert _run_export(tiny_weights, tmp_path / "model.onnx", *extra) == 2
    lines = _stderr_lines(capsys)
    assert len(lines) == 1
    assert message in lines[0]


def test_an_output_folder_that_does_not_exist_or_a_folder_as_output_exits_2(tiny_weights: Path, tmp_path: Path) -> None:
    assert _run_export(tiny_weights, tmp_path / "missing" / "model.onnx") == 2
    assert _run_export(tiny_weights, tmp_path) == 2
    assert list(tmp_path.iterdir()) == []


def test_the_runner_reports_a_file_onnxruntime_cannot_load_or_run(exported: Exported, tmp_path: Path) -> None:
    damaged = tmp_path / "damaged.onnx"
    damaged.write_bytes(b"not an onnx model")
    with pytest.raises(export.ExportCheckError, match="cannot load the exported file"):
        export.onnx_runner(onnxruntime, damaged)
    run = export.onnx_runner(onnxruntime, exported.path)
    with pytest.raises(export.ExportCheckError, match=r"cannot run the exported file on a batch of shape \[1, 3, "):
        run(torch.zeros(1, 3, EXPORT_SIZE_PX, EXPORT_SIZE_PX))


def test_an_exporter_failure_is_reported_on_one_line_with_status_1(
    tiny_weights: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def failing_export(*args: object, **kwargs: object) -> None:
        print("exporter progress line")
        raise RuntimeError("unsupported operator\nwith details")

    monkeypatch.setattr(torch.onnx, "export", failing_export)
    assert _run_export(tiny_weights, tmp_path / "model.onnx") == 1
    lines = _stderr_lines(capsys)
    assert len(lines) == 1
    assert "torch.onnx.export failed: RuntimeError: unsupported operator with details" in lines[0]
    assert "exporter progress line" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_the_detector_and_the_cli_import_without_the_onnx_packages() -> None:
    blocked = "import sys; sys.modules.update(onnx=None, onnxscript=None, onnxruntime=None)"
    code = f"{blocked}; import aegdn_core.pipeline, aegdn_core.cli_tasks; aegdn_core.cli_tasks.register"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
