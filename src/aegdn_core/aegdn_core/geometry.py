"""Exact geometry of grasp rectangles: polygons, IoU, angle differences and the success test.

Evaluation follows the rectangle metric (SPEC §5): a predicted grasp is correct when, for at
least one ground-truth rectangle, the grasp axes differ by no more than 30 degrees (modulo pi)
and the intersection over union of the two rotated rectangles exceeds the Jaccard threshold.
IoU is computed on the exact polygons with shapely, never by counting pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from shapely.geometry import Polygon

from aegdn_core.errors import InputError
from aegdn_core.grasp import GraspRectangle, rectangle_corners

__all__ = [
    "DEFAULT_IOU_THRESHOLD",
    "JACCARD_THRESHOLDS",
    "MAX_ANGLE_DIFFERENCE_RAD",
    "angle_difference_rad",
    "is_grasp_correct",
    "rectangle_iou",
    "rectangle_polygon",
]

JACCARD_THRESHOLDS: tuple[float, ...] = (0.25, 0.30, 0.35)
"""The Jaccard (IoU) thresholds at which the paper reports accuracy; 0.25 is the standard one."""

DEFAULT_IOU_THRESHOLD = JACCARD_THRESHOLDS[0]
MAX_ANGLE_DIFFERENCE_RAD = math.radians(30.0)


def rectangle_polygon(rect: GraspRectangle) -> Polygon:
    """The rectangle as a shapely polygon in pixel coordinates ``(x, y)``."""
    return Polygon(rectangle_corners(rect))


def rectangle_iou(a: GraspRectangle, b: GraspRectangle) -> float:
    """Exact intersection over union of two rotated rectangles, in ``[0, 1]``.

    Two degenerate (zero-area) rectangles have no union; their IoU is defined as 0.
    """
    poly_a = rectangle_polygon(a)
    poly_b = rectangle_polygon(b)
    intersection = poly_a.intersection(poly_b).area
    union = poly_a.area + poly_b.area - intersection
    if union <= 0.0:
        return 0.0
    return float(intersection / union)


def angle_difference_rad(a_rad: float, b_rad: float) -> float:
    """Smallest difference between two grasp axes, modulo pi, in ``[0, pi/2]``.

    A parallel-jaw grasp is unchanged by a half turn, so 89 degrees and -89 degrees are only
    2 degrees apart.
    """
    difference = abs(a_rad - b_rad) % math.pi
    return min(difference, math.pi - difference)


def is_grasp_correct(
    prediction: GraspRectangle,
    truths: Sequence[GraspRectangle],
    iou_threshold: float = DEFAULT_IOU_THRESHOLD,
    max_angle_difference_rad: float = MAX_ANGLE_DIFFERENCE_RAD,
) -> bool:
    """The rectangle metric: does ANY ground truth match ``prediction`` in angle and IoU?

    A truth matches when the angle difference (modulo pi) is at most
    ``max_angle_difference_rad`` and the IoU is strictly greater than ``iou_threshold``.
    An empty ``truths`` gives ``False``.
    """
    if not 0.0 <= iou_threshold < 1.0:
        raise InputError(f"iou_threshold must lie in [0, 1), got {iou_threshold}")
    if not 0.0 <= max_angle_difference_rad <= math.pi / 2:
        raise InputError(f"max_angle_difference_rad must lie in [0, pi/2], got {max_angle_difference_rad}")
    for truth in truths:
        # The angle test is cheap; only compute the polygon IoU when it passes.
        if angle_difference_rad(prediction.angle_rad, truth.angle_rad) > max_angle_difference_rad:
            continue
        if rectangle_iou(prediction, truth) > iou_threshold:
            return True
    return False
