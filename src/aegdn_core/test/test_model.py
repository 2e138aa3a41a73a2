"""Tests of the AE-GDN network: exact sizes, shapes, gradient flow and config validation."""

from __future__ import annotations

from typing import get_args

import pytest
import torch

from aegdn_core.model import (
    AEGDN,
    INPUT_SIZE_MULTIPLE_PX,
    MODALITY_CHANNELS,
    Modality,
    ModelConfig,
    build_model,
)

SMALL_INPUT_PX = (
    24  # the smallest side whose 2x2 bottleneck still gives BatchNorm > 1 value
)


def _parameter_count(model: torch.nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())


@pytest.mark.parametrize(
    ("modality", "expected"),
    [("depth", 1_373_802), ("rgb", 1_378_986), ("rgbd", 1_381_578)],
)
def test_parameter_count_of_each_modality_matches_the_paper_network(
    modality: Modality, expected: int
) -> None:
    assert _parameter_count(build_model(ModelConfig(modality=modality))) == expected


@pytest.mark.parametrize(
    ("dense_layers", "expected"),
    [
        (12, 957_690),
        (14, 1_089_578),
        (16, 1_230_874),
        (18, 1_381_578),
        (20, 1_541_690),
        (22, 1_711_210),
        (24, 1_890_138),
    ],
)
def test_parameter_count_for_each_dense_depth_matches_table_2(
    dense_layers: int, expected: int
) -> None:
    assert (
        _parameter_count(build_model(ModelConfig(dense_layers=dense_layers)))
        == expected
    )


def test_without_attention_no_attention_modules_or_parameters_are_built() -> None:
    with_attention = build_model(ModelConfig(attention=True))
    without = build_model(ModelConfig(attention=False))
    names = [name for name, _ in without.named_modules()]
    assert not any("attention" in name for name in names)
    # Three CA MLPs (128, 64, 32 channels, reduction 16) and three 2->1 3x3 SA convs.
    attention_parameters = 2 * (128 * 8 + 64 * 4 + 32 * 2) + 3 * 2 * 3 * 3
    assert (
        _parameter_count(with_attention) - _parameter_count(without)
        == attention_parameters
    )


def test_default_build_is_the_paper_rgbd_network_with_attention() -> None:
    model = build_model()
    assert isinstance(model, AEGDN)
    assert model.config == ModelConfig(modality="rgbd", dense_layers=18, attention=True)


@pytest.mark.parametrize("attention", [True, False])
@pytest.mark.parametrize("modality", ["depth", "rgb", "rgbd"])
def test_every_variant_outputs_four_single_channel_maps_of_the_input_size(
    modality: Modality, attention: bool
) -> None:
    config = ModelConfig(
        modality=modality, attention=attention, input_size=SMALL_INPUT_PX
    )
    model = build_model(config).eval()
    with torch.no_grad():
        outputs = model(
            torch.rand(2, config.in_channels, SMALL_INPUT_PX, SMALL_INPUT_PX)
        )
    assert isinstance(outputs, tuple)
    assert [tuple(output.shape) for output in outputs] == [
        (2, 1, SMALL_INPUT_PX, SMALL_INPUT_PX)
    ] * 4


def test_paper_input_of_300_px_gives_300_px_maps() -> None:
    model = build_model().eval()
    with torch.no_grad():
        outputs = model(torch.rand(1, 4, 300, 300))
    assert [tuple(output.shape) for output in outputs] == [(1, 1, 300, 300)] * 4


@pytest.mark.parametrize("attention", [True, False])
def test_gradient_reaches_every_parameter(attention: bool) -> None:
    torch.manual_seed(0)
    model = build_model(
        ModelConfig(attention=attention, dense_layers=2, input_size=SMALL_INPUT_PX)
    )
    model.train()
    outputs = model(torch.rand(1, 4, SMALL_INPUT_PX, SMALL_INPUT_PX))
    sum(output.sum() for output in outputs).backward()
    without_gradient = [name for name, p in model.named_parameters() if p.grad is None]
    zero_gradient = [
        name
        for name, p in model.named_parameters()
        if p.grad is not None and not p.grad.any()
    ]
    assert without_gradient == []
    assert zero_gradient == []


def test_heads_are_linear_so_outputs_can_be_negative() -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(input_size=SMALL_INPUT_PX)).eval()
    with torch.no_grad():
        outputs = model(torch.randn(1, 4, SMALL_INPUT_PX, SMALL_INPUT_PX))
    assert all((output < 0).any() for output in outputs)


@pytest.mark.parametrize(
    ("modality", "channels"), [("depth", 1), ("rgb", 3), ("rgbd", 4)]
)
def test_in_channels_follow_the_modality(modality: Modality, channels: int) -> None:
    assert ModelConfig(modality=modality).in_channels == channels


def test_modality_type_and_channel_table_agree() -> None:
    assert set(get_args(Modality)) == set(MODALITY_CHANNELS)


def test_config_round_trips_through_a_dictionary() -> None:
    config = ModelConfig(
        modality="depth", dense_layers=12, attention=False, input_size=96
    )
    assert ModelConfig.from_dict(config.to_dict()) == config


@pytest.mark.parametrize("input_size", [12, 24, 96, 300, 312])
def test_multiples_of_twelve_are_valid_input_sizes(input_size: int) -> None:
    assert ModelConfig(input_size=input_size).input_size % INPUT_SIZE_MULTIPLE_PX == 0


@pytest.mark.parametrize("input_size", [0, -12, 6, 224, 299, 301, 300.0, True])
def test_input_sizes_that_break_the_skip_connections_are_rejected(
    input_size: object,
) -> None:
    with pytest.raises(
        ValueError, match="input_size must be a positive multiple of 12"
    ):
        ModelConfig(input_size=input_size)  # type: ignore[arg-type]


@pytest.mark.parametrize("dense_layers", [0, -1, 2.5, "18", True])
def test_dense_layers_must_be_a_positive_integer(dense_layers: object) -> None:
    with pytest.raises(ValueError, match="dense_layers must be an integer >= 1"):
        ModelConfig(dense_layers=dense_layers)  # type: ignore[arg-type]


@pytest.mark.parametrize("modality", ["ir", "RGBD", "", ["rgb"]])
def test_unknown_modality_is_rejected(modality: object) -> None:
    with pytest.raises(ValueError, match="modality must be one of"):
        ModelConfig(modality=modality)  # type: ignore[arg-type]


@pytest.mark.parametrize("attention", [1, "yes", None])
def test_attention_must_be_a_bool(attention: object) -> None:
    with pytest.raises(ValueError, match="attention must be a bool"):
        ModelConfig(attention=attention)  # type: ignore[arg-type]


def test_config_dictionary_with_unknown_key_is_rejected() -> None:
    data = {**ModelConfig().to_dict(), "growth_rate": 32}
    with pytest.raises(ValueError, match=r"unknown \['growth_rate'\]"):
        ModelConfig.from_dict(data)


def test_config_dictionary_with_missing_key_is_rejected() -> None:
    data = ModelConfig().to_dict()
    del data["dense_layers"]
    with pytest.raises(ValueError, match=r"missing \['dense_layers'\]"):
        ModelConfig.from_dict(data)


def test_config_dictionary_with_bad_value_is_rejected() -> None:
    data = {**ModelConfig().to_dict(), "input_size": 301}
    with pytest.raises(ValueError, match="input_size"):
        ModelConfig.from_dict(data)


def test_network_exports_as_one_graph_for_compile_and_onnx() -> None:
    # torch.export fails on data-dependent Python control flow, as torch.compile and ONNX would.
    model = build_model(ModelConfig(dense_layers=2, input_size=SMALL_INPUT_PX)).eval()
    image = torch.rand(1, 4, SMALL_INPUT_PX, SMALL_INPUT_PX)
    exported = torch.export.export(model, (image,))
    with torch.no_grad():
        for eager, graph in zip(model(image), exported.module()(image), strict=True):
            torch.testing.assert_close(eager, graph)
