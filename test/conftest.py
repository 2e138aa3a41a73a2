"""Fixtures shared by the end-to-end tests of this folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from aegdn_core.checkpoint import save_checkpoint
from aegdn_core.model import ModelConfig, build_model

CONSTANT_WIDTH = 0.15
"""The width head's constant output: about 4 cm at the table, an opening the gripper can take."""


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Seeded random-init weights whose width head predicts a constant opening the gripper can take: a random
    width head predicts openings wider than the gripper, and every grasp would then be rightly refused."""
    path = tmp_path_factory.mktemp("weights") / "random_init.safetensors"
    torch.manual_seed(0)
    model = build_model(ModelConfig())
    with torch.no_grad():
        model.width_head.weight.zero_()
        model.width_head.bias.fill_(CONSTANT_WIDTH)
    save_checkpoint(path, model, ModelConfig())
    return path
