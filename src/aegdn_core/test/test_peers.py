"""Tests of the GG-CNN and GR-ConvNet re-implementations: published sizes, shapes, configs, exact fusion."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from aegdn_core.fusion import optimize_for_inference
from aegdn_core.peers import GGCNN, GGCNNConfig, GRConvNet, GRConvNetConfig, build_ggcnn, build_grconvnet


def _parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_ggcnn_has_the_papers_62420_parameters() -> None:
    assert _parameters(build_ggcnn()) == 62_420


def test_grconvnet_rgbd_has_1900900_parameters() -> None:
    assert _parameters(build_grconvnet()) == 1_900_900


@pytest.mark.parametrize("size", [24, 96])
def test_ggcnn_returns_four_maps_of_the_input_size(size: int) -> None:
    model = build_ggcnn(GGCNNConfig(input_size=size)).eval()
    with torch.no_grad():
        maps = model(torch.zeros(2, 1, size, size))
    assert [tuple(m.shape) for m in maps] == [(2, 1, size, size)] * 4


@pytest.mark.parametrize("size", [24, 100])
def test_grconvnet_returns_four_maps_of_the_input_size(size: int) -> None:
    model = build_grconvnet(GRConvNetConfig(input_size=size, residual_blocks=1)).eval()
    with torch.no_grad():
        maps = model(torch.zeros(1, 4, size, size))
    assert [tuple(m.shape) for m in maps] == [(1, 1, size, size)] * 4


def test_grconvnet_takes_the_papers_224_pixel_input() -> None:
    assert GRConvNetConfig(input_size=224).input_size == 224


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"input_size": 100}, "multiple of 12"), ({"in_channels": 0}, "in_channels must be >= 1")],
)
def test_ggcnn_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GGCNNConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"input_size": 30}, "multiple of 4"), ({"channels": 0}, "channels must be >= 1")],
)
def test_grconvnet_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GRConvNetConfig(**kwargs)


def _trained_looking(model: torch.nn.Module) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics, so folding has something to fold."""
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.mark.parametrize(
    ("model", "channels"),
    [
        (GGCNN(GGCNNConfig(input_size=36)), 1),
        (GRConvNet(GRConvNetConfig(input_size=36, channels=8, residual_blocks=2)), 4),
    ],
    ids=["ggcnn", "grconvnet"],
)
def test_optimised_peer_computes_the_same_maps_in_float64(model: torch.nn.Module, channels: int) -> None:
    torch.manual_seed(0)
    reference = _trained_looking(model).double()
    x = torch.randn(2, channels, 36, 36, dtype=torch.float64)
    with torch.no_grad():
        expected = reference(x)
        actual = optimize_for_inference(reference)(x)
    assert max(float((a - e).abs().max()) for a, e in zip(actual, expected, strict=True)) < 1e-9


@pytest.mark.parametrize(
    "builder",
    [
        lambda: build_ggcnn(GGCNNConfig(input_size=24)),
        lambda: build_grconvnet(GRConvNetConfig(input_size=24, residual_blocks=1)),
    ],
    ids=["ggcnn", "grconvnet"],
)
def test_peer_state_dict_round_trips_through_safetensors(builder, tmp_path) -> None:
    torch.manual_seed(0)
    original = _trained_looking(builder())
    save_file(original.state_dict(), tmp_path / "peer.safetensors")
    restored = builder()
    restored.load_state_dict(load_file(tmp_path / "peer.safetensors"))
    restored.eval()
    x = torch.randn(1, original.config.in_channels, 24, 24)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(original(x), restored(x), strict=True))
