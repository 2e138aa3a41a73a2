"""Tests of the exact inference transformations: each computes the original function and leaves it intact."""

from __future__ import annotations

import copy
import functools
import itertools

import pytest
import torch
from torch import nn

from aegdn_core.fusion import (
    SubPixelConvTranspose2d,
    compose_transposed_with_convolutions,
    fold_batchnorm,
    merge_linear_heads,
    optimize_for_inference,
    subpixel_transposed_convolutions,
)
from aegdn_core.model import AEGDN, ModelConfig, build_model
from aegdn_core.peers import GGCNNConfig, build_ggcnn

SMALL_INPUT_PX = 24  # the smallest side the network accepts
FP32_TOLERANCE = 1e-4
FP64_TOLERANCE = 1e-9


def _calibrated(model: AEGDN, batch: torch.Tensor) -> AEGDN:
    """Give BatchNorm real statistics and non-trivial affine terms, and scale the heads to unit spread.

    Freshly initialised BatchNorms (mean 0, variance 1, weight 1, bias 0) would make folding trivial,
    and uncalibrated outputs in the hundreds would hide a relative error behind an absolute tolerance.
    """
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.reset_running_stats()
                module.momentum = None
                module.weight.copy_(0.5 + torch.rand(module.num_features, generator=generator))
                module.bias.copy_(0.2 * torch.randn(module.num_features, generator=generator))
        model.train()
        model(batch)
        model.eval()
        for head, output in zip(
            (model.quality_head, model.cos_head, model.sin_head, model.width_head), model(batch), strict=True
        ):
            scale = 1.0 / float(output.std())
            head.weight.mul_(scale)
            head.bias.mul_(scale)
    return model


@functools.cache
def _shared_model_and_input(modality: str, attention: bool) -> tuple[AEGDN, torch.Tensor]:
    config = ModelConfig(modality=modality, dense_layers=3, attention=attention, input_size=SMALL_INPUT_PX)
    torch.manual_seed(0)
    batch = torch.randn(2, config.in_channels, SMALL_INPUT_PX, SMALL_INPUT_PX)
    return _calibrated(build_model(config), batch), batch


def _model_and_input(modality: str, attention: bool, dtype: torch.dtype = torch.float32) -> tuple[AEGDN, torch.Tensor]:
    """A private copy of a calibrated model (built once per variant) and a batch of two inputs."""
    model, batch = _shared_model_and_input(modality, attention)
    return copy.deepcopy(model).to(dtype), batch.to(dtype)


def _max_difference(first: tuple[torch.Tensor, ...], second: tuple[torch.Tensor, ...]) -> float:
    return max(float((a - b).abs().max()) for a, b in zip(first, second, strict=True))


VARIANTS = list(itertools.product(["depth", "rgb", "rgbd"], [True, False]))
# Every variant through the two passes that touch every layer kind; the two single passes once.
CASES = [
    *((transform, *variant) for transform in (fold_batchnorm, optimize_for_inference) for variant in VARIANTS),
    (merge_linear_heads, "rgbd", True),
    (subpixel_transposed_convolutions, "rgbd", True),
]


@pytest.mark.parametrize(("transform", "modality", "attention"), CASES, ids=lambda v: getattr(v, "__name__", str(v)))
def test_transformed_model_equals_the_original_in_float32(transform, modality: str, attention: bool) -> None:
    model, batch = _model_and_input(modality, attention)
    with torch.no_grad():
        expected = model(batch)
        actual = transform(model)(batch)
    assert _max_difference(expected, actual) < FP32_TOLERANCE
    assert all(a.shape == e.shape for a, e in zip(actual, expected, strict=True))


@pytest.mark.parametrize(("modality", "attention"), [("rgbd", True), ("depth", False)])
def test_fully_optimised_model_is_exact_in_float64(modality: str, attention: bool) -> None:
    model, batch = _model_and_input(modality, attention, torch.float64)
    with torch.no_grad():
        assert _max_difference(model(batch), optimize_for_inference(model)(batch)) < FP64_TOLERANCE


def test_transformations_leave_the_input_model_untouched() -> None:
    model, _ = _model_and_input("rgbd", True)
    model.train()
    before = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    optimize_for_inference(model)
    after = model.state_dict()
    assert model.training
    assert all(torch.equal(before[name], after[name]) for name in before)
    assert sum(isinstance(m, nn.BatchNorm2d) for m in model.modules()) > 0


def test_folding_keeps_only_the_batchnorms_that_follow_a_concatenation() -> None:
    model, _ = _model_and_input("rgbd", True)
    folded = fold_batchnorm(model)
    remaining = sum(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    # Each dense layer's pre-activation BN reads the concatenated features, not one convolution.
    assert remaining == model.config.dense_layers


def test_optimised_aegdn_has_no_transposed_convolution_and_one_merged_head_layer() -> None:
    model, _ = _model_and_input("rgbd", True)
    optimised = optimize_for_inference(model)
    assert not any(isinstance(m, nn.ConvTranspose2d) for m in optimised.modules())
    subpixel = [m for m in optimised.modules() if isinstance(m, SubPixelConvTranspose2d)]
    assert len(subpixel) == 3
    assert subpixel[-1].out_channels == 4  # dec3 and the four heads became one layer


def test_merging_skips_a_transposed_convolution_followed_by_relu() -> None:
    torch.manual_seed(0)
    model = build_ggcnn(GGCNNConfig(input_size=SMALL_INPUT_PX)).eval()
    merged = merge_linear_heads(model)
    assert sum(isinstance(m, nn.ConvTranspose2d) for m in merged.modules()) == 3
    assert sum(isinstance(m, nn.Conv2d) for m in merged.modules()) == 3 + 4


class _PaddedReader(nn.Module):
    """A transposed convolution read by a PADDED convolution: not a mergeable linear head."""

    def __init__(self) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(3, 4, 3, stride=2)
        self.read = nn.Conv2d(4, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.read(self.up(x))


def test_merging_leaves_a_padded_reader_alone_and_still_computes_the_same() -> None:
    model = _PaddedReader().eval()
    x = torch.randn(1, 3, 7, 7)
    merged = merge_linear_heads(model)
    assert isinstance(merged.get_submodule("up"), nn.ConvTranspose2d)
    assert merged.get_submodule("up").out_channels == 4
    with torch.no_grad():
        assert float((merged(x) - model(x)).abs().max()) < FP32_TOLERANCE


LAYERS = [
    # in, out, kernel, stride, padding, output_padding
    (32, 32, 9, 3, 3, 1),  # AE-GDN dec3
    (64, 32, 5, 2, 2, 1),  # AE-GDN dec2
    (128, 64, 3, 2, 1, 1),  # AE-GDN dec1
    (8, 5, 4, 2, 1, 0),
    (3, 4, 3, 2, 0, 1),  # output padding past the last computed row
    (3, 4, 2, 3, 0, 2),  # kernel smaller than stride: gaps between patches
    (4, 6, 9, 1, 4, 0),  # stride 1: a flipped convolution
    (5, 3, (3, 5), (2, 3), (1, 2), (1, 0)),  # non-square everything
]


@pytest.mark.parametrize(("c_in", "c_out", "kernel", "stride", "padding", "output_padding"), LAYERS)
def test_subpixel_layer_equals_the_transposed_convolution(c_in, c_out, kernel, stride, padding, output_padding) -> None:
    torch.manual_seed(0)
    deconv = nn.ConvTranspose2d(c_in, c_out, kernel, stride=stride, padding=padding, output_padding=output_padding)
    x = torch.randn(2, c_in, 9, 11, dtype=torch.float64)
    deconv = deconv.double()
    with torch.no_grad():
        expected = deconv(x)
        actual = SubPixelConvTranspose2d(deconv)(x)
    assert actual.shape == expected.shape
    assert float((actual - expected).abs().max()) < FP64_TOLERANCE


def test_subpixel_layer_without_bias_equals_the_transposed_convolution() -> None:
    deconv = nn.ConvTranspose2d(4, 3, 5, stride=2, padding=2, output_padding=1, bias=False)
    x = torch.randn(1, 4, 6, 6)
    with torch.no_grad():
        assert float((SubPixelConvTranspose2d(deconv)(x) - deconv(x)).abs().max()) < FP32_TOLERANCE


@pytest.mark.parametrize(
    "deconv",
    [nn.ConvTranspose2d(4, 4, 3, stride=2, groups=2), nn.ConvTranspose2d(4, 4, 3, stride=2, dilation=2)],
    ids=["groups", "dilation"],
)
def test_subpixel_form_rejects_grouped_or_dilated_layers(deconv: nn.ConvTranspose2d) -> None:
    with pytest.raises(ValueError, match="groups=1 and dilation=1"):
        SubPixelConvTranspose2d(deconv)


def test_subpixel_pass_keeps_a_layer_it_cannot_express() -> None:
    model = nn.Sequential(nn.ConvTranspose2d(4, 4, 3, stride=2, groups=2)).eval()
    rewritten = subpixel_transposed_convolutions(model)
    assert any(isinstance(m, nn.ConvTranspose2d) for m in rewritten.modules())


@pytest.mark.parametrize("with_bias", [True, False])
def test_composed_layer_equals_the_transposed_convolution_then_each_convolution(with_bias: bool) -> None:
    torch.manual_seed(0)
    deconv = nn.ConvTranspose2d(6, 5, 9, stride=3, padding=3, output_padding=1, bias=with_bias).double()
    convs = [nn.Conv2d(5, 1, 2, bias=with_bias).double() for _ in range(3)] + [nn.Conv2d(5, 2, 2).double()]
    x = torch.randn(2, 6, 7, 8, dtype=torch.float64)
    with torch.no_grad():
        features = deconv(x)
        expected = torch.cat([conv(features) for conv in convs], dim=1)
        actual = compose_transposed_with_convolutions(deconv, convs)(x)
    assert actual.shape == expected.shape
    assert float((actual - expected).abs().max()) < FP64_TOLERANCE


def test_composing_with_no_convolution_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one convolution"):
        compose_transposed_with_convolutions(nn.ConvTranspose2d(2, 2, 3), [])


@pytest.mark.parametrize(
    "conv",
    [nn.Conv2d(4, 1, 2, stride=2), nn.Conv2d(4, 1, 2, padding=1), nn.Conv2d(3, 1, 2), nn.Conv2d(4, 2, 2, groups=2)],
    ids=["strided", "padded", "wrong-channels", "grouped"],
)
def test_composing_with_a_non_linear_head_convolution_is_refused(conv: nn.Conv2d) -> None:
    with pytest.raises(ValueError, match="stride 1, padding 0"):
        compose_transposed_with_convolutions(nn.ConvTranspose2d(2, 4, 3, stride=2), [conv])


def test_composing_a_grouped_transposed_convolution_is_refused() -> None:
    with pytest.raises(ValueError, match="groups=1 and dilation=1"):
        compose_transposed_with_convolutions(nn.ConvTranspose2d(4, 4, 3, groups=2), [nn.Conv2d(4, 1, 2)])


def test_an_already_traced_model_is_transformed_again_exactly() -> None:
    model, batch = _model_and_input("depth", False)
    twice = optimize_for_inference(optimize_for_inference(model))
    with torch.no_grad():
        assert _max_difference(model(batch), twice(batch)) < FP32_TOLERANCE
