"""Per-pixel training targets from labelled grasp rectangles (GG-CNN convention, SPEC §3).

Inside the centre third of each rectangle along its opening axis (full jaw size across) a
pixel gets quality 1 (or the rectangle's robustness grade, where the labels are graded), the
rectangle's angle as ``cos 2a`` / ``sin 2a`` and its opening clipped to ``[0, width_scale_px]`` and
divided by ``width_scale_px``. Every other pixel gets quality 0,
width 0 and angle 0 (so ``cos 2a = 1``, ``sin 2a = 0``).

Pixel ``(x, y)`` (``x`` the column) is the centre of the pixel in column ``x``, row ``y``, as in
OpenCV's rasteriser, which decides membership by pixel centres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from aegdn_core.errors import InputError
from aegdn_core.grasp import GraspRectangle, rectangle_corners

__all__ = [
    "CENTRE_FRACTION",
    "WIDTH_SCALE_PX",
    "GraspTargets",
    "make_targets",
]

WIDTH_SCALE_PX = 150.0
"""Opening (pixels) that maps to a width target of 1; larger openings are clipped to it."""

CENTRE_FRACTION = 1.0 / 3.0
"""Fraction of the opening, around the centre, that is marked as a good grasp centre."""

# Fixed-point bits for cv2.fillPoly: keeps sub-pixel corner positions instead of rounding
# them to whole pixels before rasterising.
_FILL_SHIFT_BITS = 8


class GraspTargets(NamedTuple):
    """Target maps, each ``float32 [H, W]``."""

    quality: NDArray[np.float32]
    cos2: NDArray[np.float32]
    sin2: NDArray[np.float32]
    width: NDArray[np.float32]


def make_targets(
    rectangles: Sequence[GraspRectangle],
    height: int,
    width: int,
    width_scale_px: float = WIDTH_SCALE_PX,
    grades: Sequence[float] | None = None,
) -> GraspTargets:
    """Rasterise grasp rectangles into quality, angle and width targets of shape ``[height, width]``.

    Where centre regions overlap, the later rectangle in ``rectangles`` wins, so the angle and
    width at a pixel always belong to one labelled grasp rather than a blend of several. With
    ``grades`` (one per rectangle, in [0, 1]) a rectangle's quality is its grade, and rectangles are
    drawn from the weakest grade to the strongest, so where they overlap the more robust grasp wins.
    """
    if height <= 0 or width <= 0:
        raise InputError(f"target size must be positive, got {height}x{width}")
    if not math.isfinite(width_scale_px) or width_scale_px <= 0:
        raise InputError(f"width_scale_px must be positive and finite, got {width_scale_px}")

    qualities = [1.0] * len(rectangles) if grades is None else [float(grade) for grade in grades]
    if len(qualities) != len(rectangles):
        raise InputError(f"{len(qualities)} grades for {len(rectangles)} rectangles")
    if not all(math.isfinite(grade) and 0.0 <= grade <= 1.0 for grade in qualities):
        raise InputError(f"grades must lie in [0, 1], got {qualities}")
    order = sorted(range(len(rectangles)), key=qualities.__getitem__)  # stable: equal grades keep file order

    quality = np.zeros((height, width), dtype=np.float32)
    cos2 = np.ones((height, width), dtype=np.float32)
    sin2 = np.zeros((height, width), dtype=np.float32)
    width_map = np.zeros((height, width), dtype=np.float32)

    for position in order:
        rect = rectangles[position]
        values = (rect.center_x, rect.center_y, rect.angle_rad, rect.opening_px, rect.jaw_px)
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"grasp rectangle has a non-finite field: {rect}")
        centre_region = GraspRectangle(
            center_x=rect.center_x,
            center_y=rect.center_y,
            angle_rad=rect.angle_rad,
            opening_px=rect.opening_px * CENTRE_FRACTION,
            jaw_px=rect.jaw_px,
        )
        polygon = np.round(rectangle_corners(centre_region) * (1 << _FILL_SHIFT_BITS))
        polygon_fixed = [polygon.astype(np.int32).reshape(-1, 1, 2)]
        opening = min(max(rect.opening_px, 0.0), width_scale_px) / width_scale_px
        for target, value in (
            (quality, qualities[position]),
            (cos2, math.cos(2.0 * rect.angle_rad)),
            (sin2, math.sin(2.0 * rect.angle_rad)),
            (width_map, opening),
        ):
            cv2.fillPoly(target, polygon_fixed, color=(float(value),), shift=_FILL_SHIFT_BITS)

    return GraspTargets(quality=quality, cos2=cos2, sin2=sin2, width=width_map)
