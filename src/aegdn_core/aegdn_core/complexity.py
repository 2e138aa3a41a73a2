"""Parameter and multiply-accumulate (MAC) counts of a network, for reports and ablation tables.

The MAC counter hooks every ``Conv2d``, ``ConvTranspose2d`` and ``Linear`` and runs one zero
image through the model. Only those layers are counted: BatchNorm, ReLU, pooling, sigmoid and
the elementwise products and sums of the attention modules are left out (together they are well
under 1 % of the total for AE-GDN).

Transposed convolutions are counted as what they compute: every input pixel is scattered onto a
``k x k`` patch of every output channel of its group, i.e. ``H_in * W_in * C_in * (C_out / groups)
* k_h * k_w`` MACs. The ``thop`` counter instead multiplies the output size by the kernel, which
overcounts a stride-``s`` layer by ``s^2``; that is where the paper's "9.19 GFLOPs" comes from.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.hooks import RemovableHandle

from aegdn_core.model import ARCHITECTURE_NAME, ModelConfig, build_model

__all__ = [
    "ModelSummary",
    "count_macs",
    "count_parameters",
    "summarize",
]


@dataclass(frozen=True)
class ModelSummary:
    """Size and cost of one network variant at one input size (MACs for a batch of one)."""

    architecture: str
    modality: str
    dense_layers: int
    attention: bool
    input_size: int
    parameters: int
    macs: int


def count_parameters(model: nn.Module) -> int:
    """Number of learnable scalars (BatchNorm affine terms included, running statistics not)."""
    return sum(parameter.numel() for parameter in model.parameters())


def _layer_macs(module: nn.Module, inputs: tuple[Tensor, ...], output: Tensor) -> int:
    if isinstance(module, nn.ConvTranspose2d):
        kernel_h, kernel_w = module.kernel_size
        in_pixels = inputs[0].shape[-2] * inputs[0].shape[-1]
        batch = inputs[0].shape[0]
        per_pixel = (
            module.in_channels
            * (module.out_channels // module.groups)
            * kernel_h
            * kernel_w
        )
        return batch * in_pixels * per_pixel
    if isinstance(module, nn.Conv2d):
        kernel_h, kernel_w = module.kernel_size
        return (
            output.numel() * (module.in_channels // module.groups) * kernel_h * kernel_w
        )
    if isinstance(module, nn.Linear):
        return output.numel() * module.in_features
    return 0


def count_macs(model: nn.Module, input_size: int, in_channels: int) -> int:
    """MACs of one forward pass of a ``[1, in_channels, input_size, input_size]`` zero image.

    Counts ``Conv2d`` (``out_elems * C_in / groups * k_h * k_w``), ``ConvTranspose2d``
    (``in_pixels * C_in * C_out / groups * k_h * k_w``) and ``Linear`` layers only; BatchNorm,
    activations and the attention modules' elementwise operations are not counted. A module
    called twice (the shared channel-attention MLP) is counted twice. The model is run in eval
    mode without gradients and its training flag is restored afterwards.
    """
    total = 0

    def hook(module: nn.Module, inputs: tuple[Tensor, ...], output: Tensor) -> None:
        nonlocal total
        total += _layer_macs(module, inputs, output)

    reference = next(model.parameters(), None)
    device = reference.device if reference is not None else torch.device("cpu")
    dtype = reference.dtype if reference is not None else torch.float32
    handles: list[RemovableHandle] = [
        module.register_forward_hook(hook)
        for module in model.modules()
        if isinstance(module, nn.Conv2d | nn.ConvTranspose2d | nn.Linear)
    ]
    was_training = model.training
    try:
        model.eval()
        with torch.no_grad():
            model(
                torch.zeros(
                    1, in_channels, input_size, input_size, device=device, dtype=dtype
                )
            )
    finally:
        model.train(was_training)
        for handle in handles:
            handle.remove()
    return total


def summarize(config: ModelConfig) -> ModelSummary:
    """Build the variant described by ``config`` and report its parameters and MACs."""
    model = build_model(config)
    return ModelSummary(
        architecture=ARCHITECTURE_NAME,
        modality=config.modality,
        dense_layers=config.dense_layers,
        attention=config.attention,
        input_size=config.input_size,
        parameters=count_parameters(model),
        macs=count_macs(model, config.input_size, config.in_channels),
    )
