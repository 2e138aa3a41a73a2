"""The predictors' names, how each peer network was published to run, and where the peer's weights lie.

What the commands that start or compare predictors in other processes need (the benchmark, the loop),
kept apart from :mod:`aegdn_core.predictors` so that reading them does not load torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

if TYPE_CHECKING:
    from aegdn_core.symmetry import SymmetrySet

__all__ = ["PREDICTOR_NAMES", "PUBLISHED_SYMMETRY", "PredictorName", "default_grconvnet_weights_path"]

PredictorName = Literal["aegdn", "grconvnet", "ggcnn", "blob", "random"]
PREDICTOR_NAMES: tuple[str, ...] = get_args(PredictorName)
PUBLISHED_SYMMETRY: dict[str, SymmetrySet] = {"grconvnet": "none", "ggcnn": "none"}
"""How each peer network was published to run: one pass. The four-turn average is AE-GDN's own setting (the
detector's default); blob and random ignore it. Comparisons give each predictor its published setting."""

_REPO_ROOT = Path(__file__).resolve().parents[3]
_GRCONVNET_WEIGHTS_RELATIVE = Path("shared") / "models" / "grconvnet-cornell-rgbd-ch16" / "weights.safetensors"


def default_grconvnet_weights_path() -> Path:
    """The peer's published weights, kept next to the repository (``../shared/models/...``), not shipped."""
    return _REPO_ROOT.parent / _GRCONVNET_WEIGHTS_RELATIVE
