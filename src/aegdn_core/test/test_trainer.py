"""The training loop: it learns, logs, checkpoints, resumes, and stops on its budgets."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.checkpoint import load_checkpoint
from aegdn_core.datasets import GraspSample, JacquardDataset
from aegdn_core.errors import AegdnError, CheckpointError
from aegdn_core.grasp import GraspRectangle
from aegdn_core.model import ModelConfig, build_model
from aegdn_core.pipeline import INPUT_SCALE_METADATA_KEY
from aegdn_core.training import trainer
from aegdn_core.training.data import write_jacquard_view
from aegdn_core.training.trainer import TrainConfig, TrainResult, _distillation_term, _Teacher, resolve_device, train

IMAGE_PX = 48


def _scene(index: int) -> GraspSample:
    """A table at 0.6 m with a box at 0.55 m, moved with ``index``; one grasp across the box."""
    rgb = np.full((IMAGE_PX, IMAGE_PX, 3), 110, np.uint8)
    depth = np.full((IMAGE_PX, IMAGE_PX), 0.6, np.float32)
    x0, y0 = 6 + 8 * index, 10 + 4 * index
    rgb[y0 : y0 + 8, x0 : x0 + 12] = (30, 160, 220)
    depth[y0 : y0 + 8, x0 : x0 + 12] = 0.55
    grasp = GraspRectangle(x0 + 6.0, y0 + 4.0, math.pi / 2, 14.0, 6.0)
    return GraspSample(rgb, depth, (grasp,), object_id=f"box{index}", sample_id=str(index))


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models train far faster on one thread: two stall each other on a busy two-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jacquard")
    for index in range(4):
        write_jacquard_view(root, _scene(index), 0)
    return root


@pytest.fixture(scope="module")
def dataset(dataset_root: Path) -> JacquardDataset:
    return JacquardDataset(dataset_root)


def _config(out: Path, **changes: Any) -> TrainConfig:
    # 4 images, 1 held out, batch 3: one step per epoch on the same fixed batch.
    settings: dict[str, Any] = {
        "dense_layers": 1,
        "input_size": 24,
        "batch_size": 3,
        "epochs": 3,
        "augment": False,
        "test_fraction": 0.25,
        "device": "cpu",
        "progress": False,
        "output_dir": str(out),
    }
    return TrainConfig(**{**settings, **changes})


def _metrics(result: TrainResult) -> list[dict[str, Any]]:
    return [json.loads(line) for line in result.metrics_path.read_text().splitlines()]


def test_defaults_are_the_papers() -> None:
    config = TrainConfig()
    assert (config.learning_rate, config.batch_size, config.lr_step_epochs, config.lr_gamma) == (1e-3, 32, 15, 0.5)
    assert (config.epochs, config.hourglass, config.attention, config.dense_layers) == (50, True, True, 18)
    assert (config.input_size, config.modality, config.test_fraction, config.split) == (300, "rgbd", 0.1, "image")
    assert config.model_config == ModelConfig()
    assert config.loss_config.hourglass


def test_config_round_trips_through_json() -> None:
    config = TrainConfig(attention=False, hourglass=False, dense_layers=12, modality="depth", zoom_range=(0.6, 0.9))
    assert TrainConfig.from_dict(json.loads(config.to_json())) == config


def test_config_rejects_unknown_keys() -> None:
    with pytest.raises(ValueError, match=r"unknown TrainConfig keys \['momentum'\]"):
        TrainConfig.from_dict({"momentum": 0.9})


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"epochs": 0}, "epochs must be >= 1"),
        ({"batch_size": 0}, "batch_size must be >= 1"),
        ({"learning_rate": 0.0}, "learning_rate must be positive"),
        ({"learning_rate": math.inf}, "learning_rate must be positive"),
        ({"lr_step_epochs": 0}, "lr_step_epochs must be >= 1"),
        ({"lr_gamma": 0.0}, r"lr_gamma must lie in \(0, 1\]"),
        ({"split": "scene"}, "split must be one of"),
        ({"seed": -1}, "seeds must be non-negative"),
        ({"test_fraction": 1.0}, r"test_fraction must lie in \(0, 1\)"),
        ({"crop_size_px": -1}, "crop_size_px must be >= 0"),
        ({"zoom_range": (0.0, 1.0)}, "zoom_range must be"),
        ({"zoom_range": (1.0,)}, "zoom_range must be"),
        ({"num_workers": -1}, "num_workers must be >= 0"),
        ({"max_eval_images": -1}, "max_eval_images must be >= 0"),
        ({"device": "tpu"}, "device must be auto, cpu, cuda or cuda:N"),
        ({"precision": "fp16"}, "precision must be one of"),
        ({"max_steps": -1}, "max_steps must be >= 0"),
        ({"max_minutes": -1.0}, "max_minutes must be >= 0"),
        ({"input_size": 50}, "input_size"),
        ({"giou_weight": -1.0}, "giou_weight must be finite and >= 0"),
    ],
)
def test_config_rejects_invalid_settings(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(**change)


def test_resolve_device_picks_the_cpu_without_cuda() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_resolve_device_refuses_cuda_where_there_is_none() -> None:
    with pytest.raises(AegdnError, match="has no CUDA"):
        resolve_device("cuda")


def test_training_reduces_the_loss_on_a_fixed_tiny_batch(tmp_path: Path, dataset: JacquardDataset) -> None:
    result = train(_config(tmp_path, epochs=6, hourglass=False), dataset)
    losses = [line["loss"]["total"] for line in _metrics(result)]
    assert result.steps == 6
    assert losses[-1] < 0.5 * losses[0]


def test_a_run_writes_metrics_and_checkpoints_with_metadata(tmp_path: Path, dataset: JacquardDataset) -> None:
    config = _config(tmp_path, epochs=2)
    result = train(config, dataset)
    lines = _metrics(result)
    assert [line["epoch"] for line in lines] == [1, 2]
    assert [line["step"] for line in lines] == [1, 2]
    assert set(lines[0]) >= {"epoch", "step", "elapsed_s", "train_s", "lr", "loss", "accuracy", "test_images"}
    assert set(lines[0]["loss"]) == {"total", "quality", "cos2", "sin2", "width", "giou", "distil"}
    assert lines[0]["loss"]["distil"] == 0.0  # no teacher, no distillation term
    assert set(lines[0]["accuracy"]) == {"0.25", "0.30", "0.35"}
    assert lines[0]["test_images"] == 1
    assert 0 < lines[0]["elapsed_s"] <= lines[1]["elapsed_s"]
    assert lines[0]["loss"]["giou"] > 0  # the hourglass term is on by default
    last = load_checkpoint(result.last_checkpoint)
    assert last.config == config.model_config
    assert TrainConfig.from_dict(json.loads(last.metadata["train_config"])) == config
    assert (last.metadata["epoch"], last.metadata["step"]) == ("2", "2")
    assert json.loads(last.metadata["accuracy"]) == lines[1]["accuracy"]
    best = load_checkpoint(result.best_checkpoint)
    assert float(json.loads(best.metadata["accuracy"])["0.25"]) == result.best_accuracy
    assert result.stop_reason == "epochs"
    assert json.loads((tmp_path / "train_config.json").read_text()) == config.to_dict()
    assert INPUT_SCALE_METADATA_KEY not in last.metadata  # these views have no camera


def test_checkpoints_record_the_input_scale_of_training_views_with_a_camera(
    tmp_path: Path, dataset_root: Path
) -> None:
    camera = CameraIntrinsics(fx=60.0, fy=60.0, cx=23.5, cy=23.5, width=IMAGE_PX, height=IMAGE_PX)
    result = train(_config(tmp_path, epochs=1), JacquardDataset(dataset_root, camera=camera))
    # The whole 48 px view fed at 24 px, 0.6 m away, 60 px focal length: 2 px of 1 cm each per input pixel.
    recorded = load_checkpoint(result.last_checkpoint).metadata[INPUT_SCALE_METADATA_KEY]
    assert float(recorded) == pytest.approx(48 / 24 * 0.6 / 60.0)


def test_the_learning_rate_halves_every_step_epochs(tmp_path: Path, dataset: JacquardDataset) -> None:
    result = train(_config(tmp_path, epochs=3, lr_step_epochs=2, learning_rate=2e-3), dataset)
    assert [line["lr"] for line in _metrics(result)] == pytest.approx([2e-3, 2e-3, 1e-3])


def test_resuming_continues_the_step_counter_and_matches_an_unbroken_run(
    tmp_path: Path, dataset: JacquardDataset
) -> None:
    unbroken = train(_config(tmp_path / "a", epochs=3), dataset)
    train(_config(tmp_path / "b", epochs=2), dataset)
    resumed = train(_config(tmp_path / "b", epochs=3, resume=True), dataset)
    lines = _metrics(resumed)
    assert [line["epoch"] for line in lines] == [1, 2, 3]
    assert [line["step"] for line in lines] == [1, 2, 3]
    assert resumed.steps == 3
    assert lines[2]["elapsed_s"] >= lines[1]["elapsed_s"]
    state = torch.load(tmp_path / "b" / "last.optim.pt", weights_only=True)
    assert state["step"] == 3
    expected = load_checkpoint(unbroken.last_checkpoint).model.state_dict()
    actual = load_checkpoint(resumed.last_checkpoint).model.state_dict()
    for name, tensor in expected.items():
        torch.testing.assert_close(actual[name], tensor, rtol=1e-5, atol=1e-6, msg=name)
    assert [line["loss"]["total"] for line in lines] == pytest.approx(
        [line["loss"]["total"] for line in _metrics(unbroken)], rel=1e-5
    )


def test_max_steps_stops_in_the_middle_of_an_epoch_and_a_resume_does_no_more(
    tmp_path: Path, dataset: JacquardDataset
) -> None:
    config = _config(tmp_path, epochs=10, batch_size=2, max_steps=3)  # two steps per epoch
    result = train(config, dataset)
    assert (result.epoch, result.steps, result.stop_reason) == (2, 3, "max_steps")
    assert _metrics(result)[-1]["stopped"] == "max_steps"
    again = train(dataclasses.replace(config, resume=True), dataset)
    assert (again.epoch, again.steps, again.stop_reason) == (2, 3, "max_steps")
    assert len(_metrics(again)) == 2


def test_max_minutes_stops_after_the_step_that_spends_the_budget(tmp_path: Path, dataset: JacquardDataset) -> None:
    result = train(_config(tmp_path, epochs=10, max_minutes=1e-9), dataset)
    assert (result.steps, result.epoch, result.stop_reason) == (1, 1, "max_minutes")
    assert result.last_checkpoint.is_file()


def test_bf16_autocast_trains_on_the_cpu(tmp_path: Path, dataset: JacquardDataset) -> None:
    result = train(_config(tmp_path, epochs=1, precision="bf16"), dataset)
    assert math.isfinite(_metrics(result)[0]["loss"]["total"])


def test_augmented_object_wise_training_with_workers_runs(tmp_path: Path, dataset: JacquardDataset) -> None:
    config = _config(tmp_path, epochs=1, augment=True, split="object", num_workers=1, max_eval_images=1)
    result = train(config, dataset)
    assert _metrics(result)[0]["test_images"] == 1


def test_tensorboard_is_skipped_with_one_info_line_when_it_is_not_installed(
    tmp_path: Path, dataset: JacquardDataset, caplog: pytest.LogCaptureFixture
) -> None:
    try:
        import torch.utils.tensorboard  # noqa: F401
    except ImportError:
        caplog.set_level("INFO")
        train(_config(tmp_path, epochs=1), dataset)
        assert caplog.text.count("TensorBoard logging is off") == 1
    else:
        train(_config(tmp_path, epochs=1), dataset)
        assert (tmp_path / "tensorboard").is_dir()


def test_a_folder_that_holds_a_run_is_not_overwritten(tmp_path: Path, dataset: JacquardDataset) -> None:
    train(_config(tmp_path, epochs=1), dataset)
    with pytest.raises(AegdnError, match="already holds a run"):
        train(_config(tmp_path, epochs=1), dataset)


def test_a_fine_tune_starts_from_the_given_weights_with_fresh_counters(
    tmp_path: Path, dataset: JacquardDataset
) -> None:
    first = train(_config(tmp_path / "first", epochs=2), dataset)
    start = dict(load_checkpoint(first.last_checkpoint).model.named_parameters())
    # Another seed (so another initialisation) and a negligible step: what is saved is what was loaded.
    # Batch-norm statistics move with any step, so only the parameters are compared.
    tuned = train(
        _config(tmp_path / "tuned", epochs=1, seed=1, learning_rate=1e-9, init_weights=str(first.last_checkpoint)),
        dataset,
    )
    assert [(line["epoch"], line["step"]) for line in _metrics(tuned)] == [(1, 1)]
    assert _metrics(tuned)[0]["lr"] == pytest.approx(1e-9)
    tuned_state = dict(load_checkpoint(tuned.last_checkpoint).model.named_parameters())
    for name, tensor in start.items():
        torch.testing.assert_close(tuned_state[name], tensor, rtol=0, atol=1e-6, msg=name)
    fresh = train(_config(tmp_path / "fresh", epochs=1, seed=1, learning_rate=1e-9), dataset)
    fresh_state = dict(load_checkpoint(fresh.last_checkpoint).model.named_parameters())
    assert any(not torch.allclose(fresh_state[name], tensor, atol=1e-3) for name, tensor in start.items())


def test_a_fine_tune_refuses_weights_of_another_architecture(tmp_path: Path, dataset: JacquardDataset) -> None:
    first = train(_config(tmp_path / "first", epochs=1), dataset)
    with pytest.raises(CheckpointError, match=r"cannot start from .* the config asks for"):
        train(_config(tmp_path / "tuned", dense_layers=2, init_weights=str(first.last_checkpoint)), dataset)


def test_resume_needs_a_last_checkpoint(tmp_path: Path, dataset: JacquardDataset) -> None:
    with pytest.raises(CheckpointError, match=r"cannot resume: .* does not exist"):
        train(_config(tmp_path, resume=True), dataset)


def test_resume_refuses_another_architecture(tmp_path: Path, dataset: JacquardDataset) -> None:
    train(_config(tmp_path, epochs=1), dataset)
    with pytest.raises(CheckpointError, match="the config asks for"):
        train(_config(tmp_path, epochs=2, dense_layers=2, resume=True), dataset)


def _run_then_break_state(tmp_path: Path, dataset: JacquardDataset, payload: Any | None) -> None:
    train(_config(tmp_path, epochs=1), dataset)
    state = tmp_path / "last.optim.pt"
    if payload is None:
        state.unlink()
    else:
        torch.save(payload, state)


def _state(**changes: Any) -> dict[str, Any]:
    return {"format": "aegdn-train-state", "format_version": 1, "step": 1, **changes}


class _Unsafe:
    """A class a weights-only load refuses to rebuild."""


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (None, "optimizer state .* is missing"),
        ({"x": _Unsafe()}, "is not a weights-only training state"),
        ({"format": "other"}, "is not an 'aegdn-train-state' file"),
        (_state(format_version=9), "has training-state version 9"),
        (_state(step=7), "the optimizer state is from step 7, the weights from step 1"),
        (_state(), "cannot resume from .*'optimizer'"),
    ],
)
def test_resume_refuses_a_broken_optimizer_state(
    tmp_path: Path, dataset: JacquardDataset, payload: Any, message: str
) -> None:
    _run_then_break_state(tmp_path, dataset, payload)
    with pytest.raises(CheckpointError, match=message):
        train(_config(tmp_path, epochs=2, resume=True), dataset)


def test_a_training_state_that_cannot_be_written_is_reported(tmp_path: Path) -> None:
    model = build_model(ModelConfig(dense_layers=2, input_size=48))
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, 1)
    with pytest.raises(CheckpointError, match="cannot write training state"):
        trainer._save_train_state(tmp_path / "absent" / "s.pt", optimizer, scheduler, trainer._Progress())


def test_a_non_finite_loss_stops_training(
    tmp_path: Path, dataset: JacquardDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    def poisoned(config: ModelConfig) -> Any:
        model = build_model(config)
        torch.nn.init.constant_(model.quality_head.bias, math.nan)
        return model

    monkeypatch.setattr(trainer, "build_model", poisoned)
    with pytest.raises(AegdnError, match="the loss became non-finite at step 1"):
        train(_config(tmp_path), dataset)


_TWO_RANK_SCRIPT = """
import sys
import torch
from aegdn_core.datasets import JacquardDataset
from aegdn_core.training.trainer import TrainConfig, train

torch.set_num_threads(1)
settings = dict(dense_layers=1, input_size=24, batch_size=1, epochs=int(sys.argv[3]), test_fraction=0.5,
                device="cpu", progress=False, output_dir=sys.argv[2], resume=sys.argv[4] == "resume")
result = train(TrainConfig(**settings), JacquardDataset(sys.argv[1]))
print("RESULT", result.epoch, result.steps)
"""


@pytest.mark.slow
def test_two_cpu_ranks_train_with_distributed_data_parallel_and_resume(tmp_path: Path, dataset_root: Path) -> None:
    script = tmp_path / "two_ranks.py"
    script.write_text(_TWO_RANK_SCRIPT)
    out = tmp_path / "run"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", str(script)]

    def both_stages() -> subprocess.CompletedProcess:
        shutil.rmtree(out, ignore_errors=True)
        for epochs, mode in (("1", "new"), ("2", "resume")):
            completed = subprocess.run(
                [*command, str(dataset_root), str(out), epochs, mode],
                capture_output=True,
                text=True,
                timeout=240,
                check=False,
            )
            if completed.returncode != 0:
                break
        return completed

    completed = both_stages()
    # Seen once in CI: gloo aborted a rank (SIGABRT) on the shared 2-core machine. One more run of both stages
    # from scratch tells such a start-up failure apart from a bug, which fails both times.
    if completed.returncode != 0 and "SIGABRT" in completed.stderr:
        completed = both_stages()
    assert completed.returncode == 0, completed.stderr[-2000:]
    # 4 images, 2 held out: each rank trains on one image per epoch, so one step per epoch
    assert completed.stdout.count("RESULT 2 2") == 2
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(line["epoch"], line["step"], line["test_images"]) for line in lines] == [(1, 1, 2), (2, 2, 2)]


def test_the_distillation_term_is_zero_for_the_teachers_own_single_pass_and_not_for_its_average() -> None:
    torch.manual_seed(0)
    teacher = build_model(ModelConfig(dense_layers=1, input_size=24)).eval()
    inputs = torch.randn(2, 4, 24, 24)
    with torch.no_grad():
        outputs = [o.float() for o in teacher(inputs)]
    itself = _distillation_term(outputs, inputs, _Teacher(teacher, "none", 1.0), "fp32")
    averaged = _distillation_term(outputs, inputs, _Teacher(teacher, "rotations", 1.0), "fp32")
    assert float(itself) == pytest.approx(0.0, abs=1e-9)
    # A random network is far from rotation-consistent: its four-copy average differs from its single pass.
    assert float(averaged) > 1e-4


def test_distillation_pulls_the_single_pass_towards_the_teachers_average(
    tmp_path: Path, dataset: JacquardDataset
) -> None:
    teacher = train(_config(tmp_path / "teacher", epochs=1, seed=3), dataset).last_checkpoint
    student = train(
        _config(tmp_path / "student", epochs=8, learning_rate=3e-3, init_weights=str(teacher),
                distil_from=str(teacher), distil_weight=50.0),
        dataset,
    )  # fmt: skip
    distil = [line["loss"]["distil"] for line in _metrics(student)]
    assert distil[-1] < 0.7 * distil[0], distil
    plain = _metrics(train(_config(tmp_path / "plain", epochs=1), dataset))[0]["loss"]
    assert plain["distil"] == 0.0


def test_distillation_refuses_a_teacher_of_another_architecture(tmp_path: Path, dataset: JacquardDataset) -> None:
    teacher = train(_config(tmp_path / "teacher", epochs=1), dataset).last_checkpoint
    with pytest.raises(CheckpointError, match="cannot distil from"):
        train(_config(tmp_path / "student", dense_layers=2, distil_from=str(teacher)), dataset)
