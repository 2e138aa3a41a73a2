"""Grasp records shared by every stage: labels, predictions and evaluation.

Image conventions (used everywhere in this project):
- pixel coordinates are ``(x, y)`` with ``x`` the column and ``y`` the row, origin top-left;
- ``angle_rad`` is the grasp axis (the line along which the fingers close) measured from the
  image's +x axis, positive counter-clockwise *as seen on screen*; because the image y axis
  points down, the axis direction in pixel coordinates is ``(cos(angle), -sin(angle))``;
- angles are kept in ``[-pi/2, pi/2)``: a parallel-jaw grasp and its half-turn are the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DetectedGrasp",
    "GraspRectangle",
    "rectangle_corners",
    "rectangle_from_corners",
    "wrap_angle",
]


def wrap_angle(angle_rad: float) -> float:
    """Map an angle onto ``[-pi/2, pi/2)``, the range of a symmetric parallel-jaw grasp."""
    return (angle_rad + math.pi / 2) % math.pi - math.pi / 2


@dataclass(frozen=True)
class GraspRectangle:
    """An oriented grasp rectangle in image pixels.

    ``opening_px`` is the rectangle's length along the grasp axis (the gripper opening);
    ``jaw_px`` is its size across the axis (the finger width).
    """

    center_x: float
    center_y: float
    angle_rad: float
    opening_px: float
    jaw_px: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "angle_rad", wrap_angle(float(self.angle_rad)))


@dataclass(frozen=True)
class DetectedGrasp:
    """A predicted grasp: its rectangle and the network's quality in ``[0, 1]``."""

    rectangle: GraspRectangle
    quality: float


def rectangle_corners(rect: GraspRectangle) -> NDArray[np.float64]:
    """Corners ``[4, 2]`` as ``(x, y)`` in Cornell's order.

    Edges 0→1 and 2→3 run along the grasp axis (the opening); edges 1→2 and 3→0 are the jaw
    edges, where the fingers sit.
    """
    axis = np.array([math.cos(rect.angle_rad), -math.sin(rect.angle_rad)])
    across = np.array([-axis[1], axis[0]])
    centre = np.array([rect.center_x, rect.center_y])
    half_open = axis * rect.opening_px / 2
    half_jaw = across * rect.jaw_px / 2
    return np.stack(
        [
            centre - half_open - half_jaw,
            centre + half_open - half_jaw,
            centre + half_open + half_jaw,
            centre - half_open + half_jaw,
        ]
    )


def rectangle_from_corners(corners: NDArray[np.floating]) -> GraspRectangle:
    """Rectangle from four ``(x, y)`` corners whose edge 0→1 runs along the grasp axis."""
    points = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    along = points[1] - points[0]
    angle = math.atan2(-along[1], along[0])
    centre = points.mean(axis=0)
    return GraspRectangle(
        center_x=float(centre[0]),
        center_y=float(centre[1]),
        angle_rad=angle,
        opening_px=float(np.linalg.norm(along)),
        jaw_px=float(np.linalg.norm(points[2] - points[1])),
    )
