"""Tests of the inference backends: they agree with eager fp32, and fall back cleanly when a feature is missing."""

from __future__ import annotations

import copy
import functools
import logging

import pytest
import torch
from torch import nn

from aegdn_core import backends
from aegdn_core.backends import (
    BACKENDS,
    CpuFeatures,
    InferenceBackend,
    ModelBackend,
    available_backends,
    bf16_support,
    compile_support,
    make_backend,
)
from aegdn_core.model import AEGDN, ModelConfig, build_model
from aegdn_core.peers import GGCNNConfig, build_ggcnn

SMALL_INPUT_PX = 48
FP32_TOLERANCE = 1e-4
# bf16 keeps 8 significant bits; through the network that gives at most a few hundredths on maps of
# unit spread (measured: about 0.02 largest, 0.003 mean), so these bounds leave a margin of two or three.
BF16_MAX_ABS_ERROR = 0.1
BF16_MEAN_ABS_ERROR = 0.01


@functools.cache
def _shared_model() -> tuple[AEGDN, torch.Tensor]:
    config = ModelConfig(dense_layers=4, input_size=SMALL_INPUT_PX)
    torch.manual_seed(0)
    batch = torch.randn(3, config.in_channels, SMALL_INPUT_PX, SMALL_INPUT_PX)
    model = build_model(config)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.reset_running_stats()
                module.momentum = None
        model.train()
        model(batch)
        model.eval()
        for head, output in zip(
            (model.quality_head, model.cos_head, model.sin_head, model.width_head), model(batch), strict=True
        ):
            head.weight.div_(float(output.std()))
            head.bias.div_(float(output.std()))
    return model, batch


def _model() -> tuple[AEGDN, torch.Tensor]:
    model, batch = _shared_model()
    return copy.deepcopy(model), batch


def _reference(model: nn.Module, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
    with torch.no_grad():
        return model(batch)


@pytest.mark.parametrize("backend", ["eager", "folded", "fused"])
def test_fp32_backend_returns_the_eager_maps(backend: str) -> None:
    model, batch = _model()
    runner = make_backend(model, backend, "fp32")  # type: ignore[arg-type]
    maps = runner(batch)
    assert runner.name == f"{backend}-fp32"
    assert all(m.dtype == torch.float32 and m.shape == (3, 1, SMALL_INPUT_PX, SMALL_INPUT_PX) for m in maps)
    expected = _reference(model, batch)
    assert max(float((a - e).abs().max()) for a, e in zip(maps, expected, strict=True)) < FP32_TOLERANCE


@pytest.mark.skipif(bool(bf16_support("cpu")), reason="this CPU has no fast bf16")
@pytest.mark.parametrize("backend", ["eager", "folded", "fused"])
def test_bf16_backend_agrees_with_fp32_within_the_stated_tolerance(backend: str) -> None:
    model, batch = _model()
    runner = make_backend(model, backend, "bf16")  # type: ignore[arg-type]
    maps = runner(batch)
    assert runner.name == f"{backend}-bf16"
    assert all(m.dtype == torch.float32 for m in maps)
    errors = [(a - e).abs() for a, e in zip(maps, _reference(model, batch), strict=True)]
    assert max(float(e.max()) for e in errors) < BF16_MAX_ABS_ERROR
    assert max(float(e.mean()) for e in errors) < BF16_MEAN_ABS_ERROR
    # bf16 really ran: the maps differ from fp32 somewhere.
    assert max(float(e.max()) for e in errors) > 0.0


@pytest.mark.skipif(bool(bf16_support("cpu")), reason="this CPU has no fast bf16")
def test_bf16_runs_the_dense_block_in_bf16_and_the_input_layer_and_attention_in_fp32() -> None:
    model, _ = _model()
    runner = make_backend(model, "fused", "bf16")
    modules = dict(runner._module.named_modules())  # type: ignore[attr-defined]
    assert modules["enc1.conv"].weight.dtype == torch.float32  # 4 input channels
    assert modules["fuse1.spatial_attention.conv"].weight.dtype == torch.float32
    assert modules["dense.layer1.conv2"].weight.dtype == torch.bfloat16
    assert modules["dense.layer2.norm1"].weight.dtype == torch.bfloat16  # BN after a bf16 concatenation


@pytest.mark.skipif(bool(compile_support("cpu")), reason="torch.compile cannot run here")
def test_compiled_backend_returns_the_eager_maps() -> None:
    torch.manual_seed(0)
    model = build_ggcnn(GGCNNConfig(input_size=24)).eval()
    batch = torch.randn(1, 1, 24, 24)
    runner = make_backend(model, "compiled", "fp32")
    assert runner.name == "compiled-fp32"
    assert runner.fallback == ""
    maps = runner(batch)
    assert max(float((a - e).abs().max()) for a, e in zip(maps, _reference(model, batch), strict=True)) < 1e-4


@pytest.mark.skipif(bool(compile_support("cpu")), reason="torch.compile cannot run here")
def test_compiled_backend_freezes_the_weights_into_prepacked_onednn_convolutions() -> None:
    # Without freezing, every call re-lays the weights out: per-call options never reached the pass.
    torch.manual_seed(0)
    model = build_ggcnn(GGCNNConfig(input_size=24)).eval()
    runner = make_backend(model, "compiled", "fp32")
    with torch.profiler.profile() as profile:
        runner(torch.randn(1, 1, 24, 24))
    operators = {event.key for event in profile.key_averages()}
    assert "mkldnn::_convolution_pointwise" in operators
    assert "aten::mkldnn_convolution" not in operators
    assert not torch._inductor.config.freezing  # patched for the compile only


@pytest.mark.skipif(bool(compile_support("cpu")), reason="torch.compile cannot run here")
def test_compiled_backend_does_not_compile_again_for_its_first_real_batch() -> None:
    # A compile example of another dispatch key set once cost a second whole compilation at start-up.
    from torch._dynamo.utils import counters

    torch.manual_seed(0)
    model = build_ggcnn(GGCNNConfig(input_size=24)).eval()
    runner = make_backend(model, "compiled", "fp32")
    compiled_frames = counters["stats"]["unique_graphs"]
    runner(torch.randn(1, 1, 24, 24))
    assert counters["stats"]["unique_graphs"] == compiled_frames


def test_making_a_backend_leaves_the_model_as_it_was() -> None:
    model, _ = _model()
    model.train()
    before = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    for backend in ("eager", "fused"):
        make_backend(model, backend, "fp32")  # type: ignore[arg-type]
    assert model.training
    assert all(torch.equal(before[name], tensor) for name, tensor in model.state_dict().items())


def test_missing_bf16_support_falls_back_to_fp32_and_says_why(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(
        backends,
        "cpu_features",
        lambda: CpuFeatures(capability="AVX2", amx_tile=False, avx512_bf16=False, mkldnn_bf16=True),
    )
    model, batch = _model()
    with caplog.at_level(logging.WARNING, logger="aegdn_core.backends"):
        runner = make_backend(model, "fused", "bf16")
    assert runner.name == "fused-fp32"
    assert "neither AMX nor AVX512-BF16" in runner.fallback
    assert "bf16 -> fp32" in caplog.text
    assert runner(batch)[0].dtype == torch.float32


def test_bf16_is_reported_missing_when_onednn_has_no_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(
        backends,
        "cpu_features",
        lambda: CpuFeatures(capability="DEFAULT", amx_tile=False, avx512_bf16=False, mkldnn_bf16=False),
    )
    assert "oneDNN reports no bf16" in bf16_support("cpu")
    assert all(precision == "fp32" for _, precision in available_backends("cpu"))


def test_bf16_support_explains_devices_without_it() -> None:
    assert "not set up" in bf16_support("meta")
    if not torch.cuda.is_available():
        assert bf16_support("cuda") == "this GPU has no bf16"


def test_missing_compiler_falls_back_to_the_fused_backend(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(backends.shutil, "which", lambda name: None)
    model, batch = _model()
    with caplog.at_level(logging.WARNING, logger="aegdn_core.backends"):
        runner = make_backend(model, "compiled", "fp32")
    assert runner.name == "fused-fp32"
    assert "no C++ compiler" in runner.fallback
    assert "compiled -> fused" in caplog.text
    assert ("compiled", "fp32") not in available_backends("cpu")
    expected = _reference(model, batch)
    assert max(float((a - e).abs().max()) for a, e in zip(runner(batch), expected, strict=True)) < FP32_TOLERANCE


def test_a_failing_torch_compile_falls_back_to_the_fused_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken_compile(*args: object, **kwargs: object) -> object:
        raise RuntimeError("inductor exploded")

    monkeypatch.setattr(backends, "compile_support", lambda device: "")
    monkeypatch.setattr(torch, "compile", broken_compile)
    model, batch = _model()
    runner = make_backend(model, "compiled", "fp32")
    assert runner.name == "fused-fp32"
    assert "torch.compile failed: RuntimeError: inductor exploded" in runner.fallback
    assert len(runner(batch)) == 4


def test_compile_support_explains_a_missing_triton_for_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_triton(name: str, *args: object, **kwargs: object) -> object:
        if name == "triton":
            raise ImportError("no triton")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_triton)
    assert "Triton is not installed" in compile_support("cuda")


def test_compiled_backend_needs_an_example_shape_when_the_model_has_no_config(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(backends, "compile_support", lambda device: "")
    model = nn.Sequential(nn.Conv2d(1, 4, 1))
    with pytest.raises(ValueError, match="pass example_shape"):
        make_backend(model, "compiled", "fp32")


@pytest.mark.parametrize(
    ("backend", "precision", "message"),
    [("tensorrt", "fp32", "backend must be one of"), ("eager", "int8", "precision must be one of")],
)
def test_unknown_backend_or_precision_is_refused(backend: str, precision: str, message: str) -> None:
    model, _ = _model()
    with pytest.raises(ValueError, match=message):
        make_backend(model, backend, precision)  # type: ignore[arg-type]


def test_a_network_returning_the_wrong_number_of_maps_is_refused() -> None:
    runner = ModelBackend(lambda x: (x, x, x), "eager", "fp32", torch.device("cpu"), channels_last=False)
    with pytest.raises(ValueError, match="returned 3 maps, expected 4"):
        runner(torch.zeros(1, 1, 4, 4))


def test_every_backend_satisfies_the_protocol_and_eager_fp32_is_always_available() -> None:
    model, _ = _model()
    assert isinstance(make_backend(model, "eager", "fp32"), InferenceBackend)
    assert ("eager", "fp32") in available_backends()
    assert {backend for backend, _ in available_backends()} <= set(BACKENDS)
