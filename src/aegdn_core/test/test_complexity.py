"""Tests of the parameter and MAC counters."""

from __future__ import annotations

import pytest
from torch import nn

from aegdn_core.complexity import ModelSummary, count_macs, count_parameters, summarize
from aegdn_core.model import ModelConfig, build_model


def test_conv2d_macs_are_output_elements_times_kernel_volume() -> None:
    layer = nn.Conv2d(4, 8, kernel_size=3, stride=2, padding=1, groups=2)
    # Output 8 x 5 x 5 for a 10 x 10 input; each output element reads (4 / 2) x 3 x 3 inputs.
    assert count_macs(layer, input_size=10, in_channels=4) == (8 * 5 * 5) * 2 * 3 * 3


def test_transposed_conv_macs_scatter_each_input_pixel_once_without_stride_squared() -> (
    None
):
    layer = nn.ConvTranspose2d(
        6, 4, kernel_size=5, stride=2, padding=2, output_padding=1
    )
    # Each of the 7 x 7 x 6 inputs is spread onto a 5 x 5 patch of all 4 output channels.
    expected = 7 * 7 * 6 * 4 * 5 * 5
    assert count_macs(layer, input_size=7, in_channels=6) == expected


def test_linear_macs_are_inputs_times_outputs() -> None:
    layer = nn.Sequential(nn.Flatten(), nn.Linear(3 * 4 * 4, 5))
    assert count_macs(layer, input_size=4, in_channels=3) == 48 * 5


def test_counting_macs_restores_training_mode() -> None:
    model = build_model(ModelConfig(dense_layers=1, input_size=24)).train()
    count_macs(model, input_size=24, in_channels=4)
    assert model.training
    assert all(not module._forward_hooks for module in model.modules())


def test_parameter_count_includes_batchnorm_affine_but_not_running_statistics() -> None:
    layer = nn.Sequential(nn.Conv2d(2, 3, 1, bias=False), nn.BatchNorm2d(3))
    assert count_parameters(layer) == 2 * 3 + 2 * 3


def test_paper_network_costs_about_two_giga_macs() -> None:
    summary = summarize(ModelConfig())
    assert summary.parameters == 1_381_578
    assert 1.8e9 <= summary.macs <= 2.2e9


def test_summary_describes_the_requested_variant() -> None:
    config = ModelConfig(
        modality="depth", dense_layers=12, attention=False, input_size=96
    )
    summary = summarize(config)
    assert summary == ModelSummary(
        architecture="AE-GDN",
        modality="depth",
        dense_layers=12,
        attention=False,
        input_size=96,
        parameters=count_parameters(build_model(config)),
        macs=summary.macs,
    )
    # Convolution cost scales with the image area: 300 px costs (300 / 96)^2 times as much.
    full = summarize(ModelConfig(modality="depth", dense_layers=12, attention=False))
    assert full.macs == pytest.approx(summary.macs * (300 / 96) ** 2, rel=1e-3)
