"""AE-GDN training loss: map regression plus a differentiable hourglass GIoU term (SPEC §3).

``L = MSE(Q) + MSE(cos 2a) + MSE(sin 2a) + MSE(width) + w · mean(0.5 − GIoU(P, G))``

``P`` is the *hourglass* of a predicted grasp: the two triangles whose bases are the jaw edges
of the predicted rectangle and whose apexes meet at its centre; ``G`` is the ground-truth
rectangle that best matches it. The published AE-GDN code computes this term without
gradients and leaves it out of the total; here every step is a torch operation, so the
gradient reaches the angle and width heads.

Rectangles as tensors are ``[..., 5]`` = ``(cx, cy, angle_rad, opening_px, jaw_px)`` in the
convention of :class:`aegdn_core.grasp.GraspRectangle`: pixel ``x`` is the column, ``y`` the
row, and the grasp axis runs along ``(cos a, −sin a)``. Polygons are ``[..., V, 2]`` of
``(x, y)`` vertices, convex, in either winding order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from aegdn_core.errors import InputError
from aegdn_core.targets import WIDTH_SCALE_PX

__all__ = [
    "GIOU_TARGET",
    "MATCH_SHORTLIST_SIZE",
    "LossConfig",
    "LossTerms",
    "aegdn_loss",
    "convex_intersection_area",
    "hourglass_giou",
    "hourglass_iou",
    "hourglass_triangles",
    "polygon_area",
    "rectangle_vertices",
]

MATCH_SHORTLIST_SIZE = 8
"""Ground-truth rectangles, nearest by centre, among which a sample's best match is chosen."""

GIOU_TARGET = 0.5
"""An hourglass covers half of its own rectangle, so its best attainable IoU is about 0.5."""

_POSITIVE_QUALITY = 0.0
"""Target quality above which a pixel counts as a labelled grasp centre: 1 for binary labels, the grade
(at least one held run in the grading's trials) for graded ones; 0 off every label."""

# Relative tolerance of the geometric predicates: as a fraction of an edge parameter, and, times
# the squared size of the pair, in px² for the side tests and the parallel-edge test. Points this
# close to a boundary count as on it, so shared vertices and edges of touching or identical
# polygons survive float32 rounding; the area error it can add is of order tol·size².
_GEOMETRY_TOL = 1e-6
# Guard for divisions by areas (px²): keeps IoU and GIoU finite for degenerate rectangles.
_AREA_EPS = 1e-9
# Squared length of (cos 2a, sin 2a) below which the decoded angle is undefined.
_ANGLE_NORM_EPS = 1e-12
# Sort key for invalid candidate vertices: larger than any atan2 value, so they sort last.
_INVALID_SORT_KEY = 4.0


@dataclass(frozen=True)
class LossConfig:
    """Weights and decoding constants of :func:`aegdn_loss`.

    ``samples_per_image`` predicted grasps per image enter the GIoU term; ``width_scale_px`` is
    the opening that the width map's value 1 stands for; ``jaw_to_opening_ratio`` gives the
    predicted rectangle's jaw size from its opening (SPEC §1).

    ``pose_loss_on_grasps_only`` takes the cos 2θ, sin 2θ and width MSEs over the labelled grasp
    pixels only (the quality MSE stays over the whole map). SPEC §3 averages them over every pixel;
    with sparse labels (our synthetic set: ~9 rectangles a scene, under 1 % of pixels) that average
    is dominated by the background targets and drove every predicted opening to 0 and every angle
    to 0 in our first training run, while the angle and width are only ever read at a grasp.
    """

    hourglass: bool = True
    pose_loss_on_grasps_only: bool = False
    giou_weight: float = 1.0
    angle_weight: float = 1.0
    """Factor on the cos 2θ and sin 2θ MSEs in ``total`` (1 in SPEC §3; the terms are reported unweighted)."""
    samples_per_image: int = 16
    width_scale_px: float = WIDTH_SCALE_PX
    jaw_to_opening_ratio: float = 0.5

    def __post_init__(self) -> None:
        if not math.isfinite(self.giou_weight) or self.giou_weight < 0:
            raise InputError(f"giou_weight must be finite and >= 0, got {self.giou_weight}")
        if not math.isfinite(self.angle_weight) or self.angle_weight < 0:
            raise InputError(f"angle_weight must be finite and >= 0, got {self.angle_weight}")
        if self.samples_per_image < 1:
            raise InputError(f"samples_per_image must be >= 1, got {self.samples_per_image}")
        if not math.isfinite(self.width_scale_px) or self.width_scale_px <= 0:
            raise InputError(f"width_scale_px must be positive, got {self.width_scale_px}")
        if not math.isfinite(self.jaw_to_opening_ratio) or self.jaw_to_opening_ratio <= 0:
            raise InputError(f"jaw_to_opening_ratio must be positive, got {self.jaw_to_opening_ratio}")


class LossTerms(NamedTuple):
    """Scalar loss tensors; ``giou`` is ``mean(0.5 − GIoU)`` before ``giou_weight``."""

    total: Tensor
    quality: Tensor
    cos2: Tensor
    sin2: Tensor
    width: Tensor
    giou: Tensor


def _cross(u: Tensor, v: Tensor) -> Tensor:
    """z component of the 2-D cross product of ``[..., 2]`` vectors."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def rectangle_vertices(params: Tensor) -> Tensor:
    """Corners ``[..., 4, 2]`` of rectangles ``[..., 5]``, in ``grasp.rectangle_corners`` order.

    Edges 0→1 and 2→3 run along the grasp axis, 1→2 and 3→0 are the jaw edges.
    """
    centre = params[..., 0:2]
    angle = params[..., 2]
    axis = torch.stack([torch.cos(angle), -torch.sin(angle)], dim=-1)
    across = torch.stack([-axis[..., 1], axis[..., 0]], dim=-1)
    half_open = axis * (params[..., 3:4] / 2)
    half_jaw = across * (params[..., 4:5] / 2)
    return torch.stack(
        [
            centre - half_open - half_jaw,
            centre + half_open - half_jaw,
            centre + half_open + half_jaw,
            centre - half_open + half_jaw,
        ],
        dim=-2,
    )


def hourglass_triangles(params: Tensor) -> Tensor:
    """The hourglass ``[..., 2, 3, 2]`` of rectangles ``[..., 5]``.

    Triangle 0 is (corner 1, corner 2, centre), triangle 1 is (corner 3, corner 0, centre): their
    bases are the jaw edges, where the fingers sit, and together they cover half the rectangle.
    """
    corners = rectangle_vertices(params)
    centre = params[..., 0:2]
    first = torch.stack([corners[..., 1, :], corners[..., 2, :], centre], dim=-2)
    second = torch.stack([corners[..., 3, :], corners[..., 0, :], centre], dim=-2)
    return torch.stack([first, second], dim=-3)


def polygon_area(polygon: Tensor) -> Tensor:
    """Unsigned area ``[...]`` of simple polygons ``[..., V, 2]`` (shoelace formula)."""
    following = torch.roll(polygon, shifts=-1, dims=-2)
    return _cross(polygon, following).sum(dim=-1).abs() / 2


def _signed_area_xy(x: Tensor, y: Tensor) -> Tensor:
    """Signed shoelace area ``[...]`` of polygons given as ``x, y [..., V]``."""
    return (x * torch.roll(y, -1, dims=-1) - y * torch.roll(x, -1, dims=-1)).sum(dim=-1) / 2


def _inside_convex(px: Tensor, py: Tensor, qx: Tensor, qy: Tensor, tolerance: Tensor) -> Tensor:
    """Bool ``[..., P]``: points ``px, py [..., P]`` lie in or on convex polygons ``qx, qy [..., V]``.

    Either winding works: the side of each edge is multiplied by the sign of the polygon's
    area. ``tolerance [...]`` is in cross-product units (px²). Called without gradients: the
    result is only a mask.
    """
    winding = torch.where(_signed_area_xy(qx, qy) < 0, -1.0, 1.0).to(qx.dtype)
    ex = (torch.roll(qx, -1, dims=-1) - qx).unsqueeze(-2)
    ey = (torch.roll(qy, -1, dims=-1) - qy).unsqueeze(-2)
    side = ex * (py.unsqueeze(-1) - qy.unsqueeze(-2)) - ey * (px.unsqueeze(-1) - qx.unsqueeze(-2))
    side = side * winding[..., None, None]
    return (side >= -tolerance[..., None, None]).all(dim=-1)


def convex_intersection_area(poly_a: Tensor, poly_b: Tensor) -> Tensor:
    """Area ``[...]`` of the intersection of convex polygons ``[..., A, 2]`` and ``[..., B, 2]``.

    Leading dimensions broadcast; either winding order works. The intersection is the convex
    hull of three candidate sets: vertices of A inside B, vertices of B inside A and crossings
    of an edge of A with an edge of B. Candidates are masked (decided without gradients),
    ordered by angle around their mean and closed with the shoelace formula; invalid slots
    repeat the first valid vertex and so add nothing. Every value that reaches the result is
    finite, so parallel edges, touching or empty intersections and zero-area polygons give
    finite gradients.
    """
    batch = torch.broadcast_shapes(poly_a.shape[:-2], poly_b.shape[:-2])
    a = poly_a.expand(*batch, *poly_a.shape[-2:])
    b = poly_b.expand(*batch, *poly_b.shape[-2:])
    # Working near the origin keeps float32 products of pixel coordinates accurate.
    origin = ((a.mean(dim=-2) + b.mean(dim=-2)) / 2).detach().unsqueeze(-2)
    # Separate contiguous x and y tensors: the arithmetic below is far faster than on
    # interleaved [..., 2] views.
    ax, ay = ((a - origin).movedim(-1, 0)).contiguous()
    bx, by = ((b - origin).movedim(-1, 0)).contiguous()

    eax = torch.roll(ax, -1, dims=-1) - ax
    eay = torch.roll(ay, -1, dims=-1) - ay
    ebx = torch.roll(bx, -1, dims=-1) - bx
    eby = torch.roll(by, -1, dims=-1) - by
    # Pairs [..., A, B]: edge i of A is ax + t·eax, edge j of B is bx + u·ebx.
    gap_x = bx.unsqueeze(-2) - ax.unsqueeze(-1)
    gap_y = by.unsqueeze(-2) - ay.unsqueeze(-1)
    denom = eax.unsqueeze(-1) * eby.unsqueeze(-2) - eay.unsqueeze(-1) * ebx.unsqueeze(-2)
    with torch.no_grad():
        size = torch.maximum(
            torch.cat([ax, bx], dim=-1).abs().amax(dim=-1),
            torch.cat([ay, by], dim=-1).abs().amax(dim=-1),
        )
        # One tolerance in px² per pair; dropping a crossing of edges this close to parallel,
        # or keeping a vertex this close outside, changes the area by at most about it.
        tolerance = _GEOMETRY_TOL * size.square()
        crossing = denom.abs() > tolerance[..., None, None]
    # Parallel pairs divide by 1 instead of ~0; they are masked out, but their values must stay
    # finite because a masked NaN still poisons the backward pass of torch.where.
    safe_denom = torch.where(crossing, denom, torch.ones_like(denom))
    t = (gap_x * eby.unsqueeze(-2) - gap_y * ebx.unsqueeze(-2)) / safe_denom
    u = (gap_x * eay.unsqueeze(-1) - gap_y * eax.unsqueeze(-1)) / safe_denom
    cross_x = (ax.unsqueeze(-1) + t * eax.unsqueeze(-1)).flatten(-2)
    cross_y = (ay.unsqueeze(-1) + t * eay.unsqueeze(-1)).flatten(-2)

    with torch.no_grad():
        low, high = -_GEOMETRY_TOL, 1 + _GEOMETRY_TOL
        crossing = crossing & (t >= low) & (t <= high) & (u >= low) & (u <= high)
        valid = torch.cat(
            [
                _inside_convex(ax, ay, bx, by, tolerance),
                _inside_convex(bx, by, ax, ay, tolerance),
                crossing.flatten(-2),
            ],
            dim=-1,
        )
    xs = torch.cat([ax, bx, cross_x], dim=-1)
    ys = torch.cat([ay, by, cross_y], dim=-1)

    with torch.no_grad():
        count = valid.sum(dim=-1, keepdim=True)
        mean_x = torch.where(valid, xs, 0.0).sum(dim=-1, keepdim=True) / count.clamp(min=1)
        mean_y = torch.where(valid, ys, 0.0).sum(dim=-1, keepdim=True) / count.clamp(min=1)
        key = torch.atan2(ys - mean_y, xs - mean_x)
        key = torch.where(valid, key, _INVALID_SORT_KEY)
        order = torch.argsort(key, dim=-1)
        ordered_valid = torch.gather(valid, -1, order)
    ox = torch.gather(xs, -1, order) - mean_x
    oy = torch.gather(ys, -1, order) - mean_y
    ox = torch.where(ordered_valid, ox, ox[..., :1])
    oy = torch.where(ordered_valid, oy, oy[..., :1])
    # Sorting by increasing atan2 winds counter-clockwise in x-y axes, so the signed area is
    # >= 0 up to rounding. It can never exceed either polygon's area; the bound also zeroes
    # the case of a polygon shrunk to a point, which every point passes as "inside".
    area = _signed_area_xy(ox, oy).clamp(min=0)
    area = torch.minimum(area, _signed_area_xy(ax, ay).abs())
    area = torch.minimum(area, _signed_area_xy(bx, by).abs())
    return torch.where(count.squeeze(-1) >= 3, area, torch.zeros_like(area))


def _hourglass_overlap(pred: Tensor, truth: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Intersection, union and enclosing-box area of hourglass(pred) and rectangle(truth)."""
    pred, truth = torch.broadcast_tensors(pred, truth)
    triangles = hourglass_triangles(pred)
    truth_corners = rectangle_vertices(truth)
    intersection = convex_intersection_area(triangles, truth_corners.unsqueeze(-3)).sum(dim=-1)
    area_pred = (pred[..., 3] * pred[..., 4]).abs() / 2
    area_truth = (truth[..., 3] * truth[..., 4]).abs()
    union = area_pred + area_truth - intersection
    # The hourglass's vertices are the rectangle's corners and its centre, so the rectangle's
    # corners bound it.
    points = torch.cat([rectangle_vertices(pred), truth_corners], dim=-2)
    extent = points.amax(dim=-2) - points.amin(dim=-2)
    enclosing = extent[..., 0] * extent[..., 1]
    return intersection, union, enclosing


def hourglass_iou(pred: Tensor, truth: Tensor) -> Tensor:
    """IoU ``[...]`` of the hourglass of ``pred [..., 5]`` with the rectangle ``truth [..., 5]``."""
    intersection, union, _ = _hourglass_overlap(pred, truth)
    return intersection / union.clamp(min=_AREA_EPS)


def hourglass_giou(pred: Tensor, truth: Tensor) -> Tensor:
    """GIoU ``[...]`` of the hourglass of ``pred [..., 5]`` with the rectangle ``truth [..., 5]``.

    ``GIoU = IoU − (E − U) / E`` with ``U`` the union and ``E`` the smallest axis-aligned box
    containing both shapes. In ``(−1, 1]``; below 0 for disjoint shapes; about 0.5 at best,
    because the hourglass covers half of its rectangle.
    """
    intersection, union, enclosing = _hourglass_overlap(pred, truth)
    union = union.clamp(min=_AREA_EPS)
    enclosing = enclosing.clamp(min=_AREA_EPS)
    return intersection / union - (enclosing - union) / enclosing


def _safe_half_angle(cos2: Tensor, sin2: Tensor) -> Tensor:
    """``atan2(sin2, cos2) / 2``, with angle 0 and zero gradient where both inputs vanish.

    The guard makes that case explicit instead of relying on how a torch version differentiates
    ``atan2`` at the origin.
    """
    defined = cos2 * cos2 + sin2 * sin2 > _ANGLE_NORM_EPS
    safe_cos = torch.where(defined, cos2, torch.ones_like(cos2))
    safe_sin = torch.where(defined, sin2, torch.zeros_like(sin2))
    return torch.atan2(safe_sin, safe_cos) / 2


def _check_maps(maps: Sequence[Tensor], name: str) -> None:
    if len(maps) != 4:
        raise InputError(f"{name} must be 4 maps (quality, cos2, sin2, width), got {len(maps)}")
    shape = maps[0].shape
    if len(shape) != 4 or shape[1] != 1:
        raise InputError(f"{name} maps must be [N, 1, H, W], got {tuple(shape)}")
    if any(m.shape != shape for m in maps):
        raise InputError(f"{name} maps differ in shape: {[tuple(m.shape) for m in maps]}")


def _pad_truth(truth_rectangles: Sequence[Tensor], like: Tensor) -> tuple[Tensor, Tensor]:
    """Ground truth as ``[N, M, 5]`` plus a validity mask ``[N, M]``.

    Padding is a unit square at the origin rather than zeros, so that masked slots still give
    finite geometry.
    """
    rows = max((int(r.shape[0]) for r in truth_rectangles), default=0)
    rows = max(rows, 1)
    padded = like.new_ones((len(truth_rectangles), rows, 5))
    padded[..., 0:3] = 0.0
    valid = torch.zeros((len(truth_rectangles), rows), dtype=torch.bool, device=like.device)
    for index, rects in enumerate(truth_rectangles):
        if rects.dim() != 2 or rects.shape[-1] != 5:
            raise InputError(f"truth rectangles of image {index} must be [M, 5], got {tuple(rects.shape)}")
        count = int(rects.shape[0])
        padded[index, :count] = rects.detach().to(dtype=like.dtype, device=like.device)
        valid[index, :count] = True
    return padded, valid


def _sample_predictions(prediction: Sequence[Tensor], positive: Tensor, config: LossConfig) -> tuple[Tensor, Tensor]:
    """Predicted rectangles ``[N, K, 5]`` at up to K positive pixels per image, and their mask.

    The pixels are the positive-target pixels with the highest predicted quality. That choice
    is deterministic (no random state in the loss) and puts the geometric term where the
    detector's argmax-Q decoding will actually read its grasp at inference.
    """
    quality, cos2, sin2, width = (m.flatten(1) for m in prediction)
    columns = prediction[0].shape[-1]
    samples = min(config.samples_per_image, quality.shape[1])
    scores = torch.where(positive.flatten(1), quality.detach(), -math.inf)
    best, pixel = torch.topk(scores, samples, dim=1)
    sampled = torch.isfinite(best)
    angle = _safe_half_angle(torch.gather(cos2, 1, pixel), torch.gather(sin2, 1, pixel))
    opening = torch.gather(width, 1, pixel) * config.width_scale_px
    params = torch.stack(
        [
            (pixel % columns).to(quality.dtype),
            torch.div(pixel, columns, rounding_mode="floor").to(quality.dtype),
            angle,
            opening,
            opening * config.jaw_to_opening_ratio,
        ],
        dim=-1,
    )
    return params, sampled


def _match_truth(pred: Tensor, truth: Tensor, truth_valid: Tensor) -> Tensor:
    """For ``pred [N, K, 5]``, the best-matching rows of ``truth [N, M, 5]``, as ``[N, K, 5]``.

    Shortlists the ``MATCH_SHORTLIST_SIZE`` nearest centres (cheap, so images with hundreds of
    labels stay fast), then takes the one with the highest hourglass GIoU: the rectangle that
    this sample's loss term can best be explained by.
    """
    with torch.no_grad():
        distance = (pred[..., None, 0:2] - truth[:, None, :, 0:2]).square().sum(dim=-1)
        distance = torch.where(truth_valid[:, None, :], distance, torch.full_like(distance, math.inf))
        shortlist_size = min(MATCH_SHORTLIST_SIZE, truth.shape[1])
        nearest, shortlist = torch.topk(-distance, shortlist_size, dim=-1)
        batch_index = torch.arange(truth.shape[0], device=truth.device)[:, None, None]
        candidates = truth[batch_index, shortlist]
        score = hourglass_giou(pred.detach().unsqueeze(-2), candidates)
        score = torch.where(torch.isfinite(nearest), score, torch.full_like(score, -math.inf))
        choice = torch.gather(shortlist, -1, score.argmax(dim=-1, keepdim=True)).squeeze(-1)
    return truth[batch_index.squeeze(-1), choice]


def aegdn_loss(
    prediction: Sequence[Tensor],
    targets: Sequence[Tensor],
    truth_rectangles: Sequence[Tensor],
    config: LossConfig,
) -> LossTerms:
    """The AE-GDN loss of a batch.

    ``prediction`` and ``targets`` are (quality, cos2, sin2, width) maps, each ``[N, 1, H, W]``;
    ``truth_rectangles[i]`` is ``[M_i, 5]`` for image ``i`` in the maps' pixel frame. Each MSE is
    a mean over pixels. The GIoU term is ``mean(0.5 − GIoU)`` over every sampled grasp of the
    batch (see :func:`_sample_predictions`); images without labels or without positive pixels
    add no samples, and with no sample at all the term is a zero that still belongs to the
    graph. With ``config.hourglass`` off the term is exactly 0 and left out of ``total``.
    """
    _check_maps(prediction, "prediction")
    _check_maps(targets, "targets")
    if prediction[0].shape != targets[0].shape:
        raise InputError(
            f"prediction {tuple(prediction[0].shape)} and targets {tuple(targets[0].shape)} differ in shape"
        )
    if len(truth_rectangles) != prediction[0].shape[0]:
        raise InputError(f"{len(truth_rectangles)} truth rectangle sets for a batch of {prediction[0].shape[0]} images")

    positive = targets[0].detach() > _POSITIVE_QUALITY
    quality = torch.nn.functional.mse_loss(prediction[0], targets[0])
    if config.pose_loss_on_grasps_only:
        weight = positive.to(prediction[0].dtype)
        count = weight.sum().clamp(min=1.0)
        cos2, sin2, width = (
            ((p - t) ** 2 * weight).sum() / count for p, t in zip(prediction[1:], targets[1:], strict=True)
        )
    else:
        cos2, sin2, width = (
            torch.nn.functional.mse_loss(p, t) for p, t in zip(prediction[1:], targets[1:], strict=True)
        )
    total = quality + config.angle_weight * (cos2 + sin2) + width
    if not config.hourglass:
        giou = prediction[0].new_zeros(())
        return LossTerms(total, quality, cos2, sin2, width, giou)

    truth, truth_valid = _pad_truth(truth_rectangles, prediction[0])
    pred_params, sampled = _sample_predictions(prediction, positive, config)
    sampled = sampled & truth_valid.any(dim=1, keepdim=True)
    matched = _match_truth(pred_params, truth, truth_valid)
    per_sample = GIOU_TARGET - hourglass_giou(pred_params, matched)
    per_sample = torch.where(sampled, per_sample, torch.zeros_like(per_sample))
    giou = per_sample.sum() / sampled.sum().clamp(min=1)
    total = total + config.giou_weight * giou
    return LossTerms(total, quality, cos2, sin2, width, giou)
