"""Input modalities of the network and their channel counts; torch-free so every stage can import it.

RGB-D inputs stack their channels as ``[depth, R, G, B]`` (SPEC §2).
"""

from collections.abc import Mapping
from typing import Literal

__all__ = ["MODALITIES", "MODALITY_CHANNELS", "Modality"]

Modality = Literal["depth", "rgb", "rgbd"]
MODALITY_CHANNELS: Mapping[str, int] = {"depth": 1, "rgb": 3, "rgbd": 4}
MODALITIES: tuple[str, ...] = tuple(MODALITY_CHANNELS)
