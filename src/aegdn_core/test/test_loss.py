"""Tests of the polygon geometry, the hourglass GIoU and the AE-GDN loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from aegdn_core.errors import InputError
from aegdn_core.grasp import GraspRectangle, rectangle_corners
from aegdn_core.loss import (
    LossConfig,
    LossTerms,
    aegdn_loss,
    convex_intersection_area,
    hourglass_giou,
    hourglass_iou,
    hourglass_triangles,
    polygon_area,
    rectangle_vertices,
)
from aegdn_core.targets import WIDTH_SCALE_PX, make_targets

PAIRS = 300
AREA_TOL_PX2 = 1e-4
SIZE = 64


def _random_rectangles(generator: torch.Generator, count: int) -> torch.Tensor:
    """Rectangles ``[count, 5]`` in float64, crowded enough that about half the pairs overlap."""
    centre = torch.rand(count, 2, generator=generator, dtype=torch.float64) * 40
    angle = (torch.rand(count, 1, generator=generator, dtype=torch.float64) - 0.5) * math.pi
    size = torch.rand(count, 2, generator=generator, dtype=torch.float64) * 30 + 1
    return torch.cat([centre, angle, size], dim=-1)


def _shapely_areas(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    areas = [Polygon(a.numpy()).intersection(Polygon(b.numpy())).area for a, b in zip(first, second, strict=True)]
    return torch.tensor(areas, dtype=torch.float64)


def _rect(cx: float, cy: float, angle: float, opening: float, jaw: float) -> torch.Tensor:
    return torch.tensor([[cx, cy, angle, opening, jaw]], dtype=torch.float64)


# --- polygons --------------------------------------------------------------------------------


def test_rectangle_vertices_match_grasp_rectangle_corners() -> None:
    params = _random_rectangles(torch.Generator().manual_seed(0), 20)
    vertices = rectangle_vertices(params)
    for row, corners in zip(params, vertices, strict=True):
        expected = rectangle_corners(GraspRectangle(*row.tolist()))
        np.testing.assert_allclose(corners.numpy(), expected, atol=1e-9)


def test_hourglass_triangles_have_the_jaw_edges_as_bases_and_the_centre_as_apex() -> None:
    params = _rect(10.0, 20.0, 0.3, 40.0, 16.0)
    corners = rectangle_vertices(params)[0]
    triangles = hourglass_triangles(params)[0]
    torch.testing.assert_close(triangles[0, :2], corners[[1, 2]])
    torch.testing.assert_close(triangles[1, :2], corners[[3, 0]])
    torch.testing.assert_close(triangles[:, 2], params[0, :2].expand(2, 2))


def test_hourglass_covers_half_of_its_rectangle() -> None:
    params = _random_rectangles(torch.Generator().manual_seed(1), 50)
    hourglass_area = polygon_area(hourglass_triangles(params)).sum(dim=-1)
    torch.testing.assert_close(hourglass_area, params[:, 3] * params[:, 4] / 2)


def test_intersection_area_of_random_rectangle_pairs_matches_shapely() -> None:
    generator = torch.Generator().manual_seed(2)
    first = rectangle_vertices(_random_rectangles(generator, PAIRS))
    second = rectangle_vertices(_random_rectangles(generator, PAIRS))
    expected = _shapely_areas(first, second)
    assert (expected > 0).float().mean() > 0.3
    torch.testing.assert_close(convex_intersection_area(first, second), expected, atol=AREA_TOL_PX2, rtol=0)


def test_intersection_area_of_random_triangle_rectangle_pairs_matches_shapely() -> None:
    generator = torch.Generator().manual_seed(3)
    # Random vertices give both windings, which the intersection must not care about.
    triangles = torch.rand(PAIRS, 3, 2, generator=generator, dtype=torch.float64) * 45
    rectangles = rectangle_vertices(_random_rectangles(generator, PAIRS))
    expected = _shapely_areas(triangles, rectangles)
    assert (expected > 0).float().mean() > 0.3
    torch.testing.assert_close(convex_intersection_area(triangles, rectangles), expected, atol=AREA_TOL_PX2, rtol=0)
    torch.testing.assert_close(convex_intersection_area(rectangles, triangles), expected, atol=AREA_TOL_PX2, rtol=0)


def test_intersection_area_broadcasts_leading_dimensions() -> None:
    generator = torch.Generator().manual_seed(4)
    triangles = torch.rand(5, 2, 3, 2, generator=generator, dtype=torch.float64) * 45
    rectangle = rectangle_vertices(_random_rectangles(generator, 5)).unsqueeze(1)
    broadcast = convex_intersection_area(triangles, rectangle)
    assert broadcast.shape == (5, 2)
    torch.testing.assert_close(broadcast[:, 1], convex_intersection_area(triangles[:, 1], rectangle[:, 0]))


def test_intersection_with_a_polygon_shrunk_to_a_point_is_zero() -> None:
    point = torch.full((1, 3, 2), 5.0, dtype=torch.float64)
    rectangle = rectangle_vertices(_rect(5.0, 5.0, 0.2, 20.0, 10.0))
    assert convex_intersection_area(point, rectangle).item() == 0.0


# --- hourglass GIoU ---------------------------------------------------------------------------


def test_hourglass_iou_with_its_own_rectangle_is_one_half() -> None:
    params = _random_rectangles(torch.Generator().manual_seed(5), 100)
    iou = hourglass_iou(params, params)
    torch.testing.assert_close(iou, torch.full_like(iou, 0.5), atol=1e-6, rtol=0)


def test_hourglass_giou_of_an_axis_aligned_rectangle_with_itself_is_one_half() -> None:
    params = _rect(30.0, 30.0, 0.0, 40.0, 20.0)
    assert hourglass_giou(params, params).item() == pytest.approx(0.5, abs=1e-9)


def test_giou_of_disjoint_shapes_is_negative() -> None:
    pred = _rect(0.0, 0.0, 0.4, 20.0, 10.0)
    truth = _rect(100.0, 50.0, -0.3, 30.0, 12.0)
    assert hourglass_iou(pred, truth).item() == 0.0
    assert hourglass_giou(pred, truth).item() < 0.0


def test_giou_falls_as_the_prediction_moves_away() -> None:
    truth = _rect(50.0, 50.0, 0.2, 40.0, 20.0)
    gious = [hourglass_giou(_rect(50.0 + shift, 50.0, 0.2, 40.0, 20.0), truth).item() for shift in (0, 10, 30, 80)]
    assert gious == sorted(gious, reverse=True)
    assert gious[0] > gious[-1]


def test_giou_gradient_reaches_angle_and_opening_of_a_misaligned_pair() -> None:
    pred = _rect(52.0, 49.0, 0.5, 30.0, 15.0).requires_grad_()
    truth = _rect(50.0, 50.0, 0.1, 40.0, 20.0)
    hourglass_giou(pred, truth).sum().backward()
    assert pred.grad is not None
    gradient = pred.grad[0]
    assert torch.isfinite(gradient).all()
    assert gradient[2] != 0.0
    assert gradient[3] != 0.0


def test_gradient_step_on_the_angle_turns_the_prediction_towards_the_truth() -> None:
    truth = _rect(50.0, 50.0, 0.1, 40.0, 20.0)
    pred = _rect(50.0, 50.0, 0.5, 40.0, 20.0).requires_grad_()
    hourglass_giou(pred, truth).sum().backward()
    assert pred.grad is not None
    # Ascending GIoU must lower the angle from 0.5 towards the truth's 0.1.
    assert pred.grad[0, 2] < 0.0


DEGENERATE_PAIRS = {
    "identical": ((30.0, 30.0, 0.3, 40.0, 20.0), (30.0, 30.0, 0.3, 40.0, 20.0)),
    "identical_axis_aligned": ((30.0, 30.0, 0.0, 40.0, 20.0), (30.0, 30.0, 0.0, 40.0, 20.0)),
    "touching_at_an_edge": ((30.0, 30.0, 0.0, 40.0, 20.0), (70.0, 30.0, 0.0, 40.0, 20.0)),
    "touching_at_a_corner": ((30.0, 30.0, 0.0, 40.0, 20.0), (70.0, 50.0, 0.0, 40.0, 20.0)),
    "fully_contained": ((30.0, 30.0, 0.2, 10.0, 5.0), (30.0, 30.0, 0.2, 60.0, 40.0)),
    "containing": ((30.0, 30.0, 0.2, 80.0, 40.0), (30.0, 30.0, 0.2, 20.0, 10.0)),
    "parallel_edges_overlapping": ((30.0, 30.0, 0.0, 40.0, 20.0), (45.0, 30.0, 0.0, 40.0, 20.0)),
    "parallel_edges_shifted_across": ((30.0, 30.0, 0.0, 40.0, 20.0), (30.0, 35.0, 0.0, 40.0, 20.0)),
    "disjoint": ((0.0, 0.0, 0.0, 10.0, 5.0), (200.0, 200.0, 0.0, 10.0, 5.0)),
    "zero_opening_prediction": ((30.0, 30.0, 0.0, 0.0, 0.0), (30.0, 30.0, 0.0, 40.0, 20.0)),
    "negative_opening_prediction": ((30.0, 30.0, 0.3, -40.0, -20.0), (30.0, 30.0, 0.3, 40.0, 20.0)),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", sorted(DEGENERATE_PAIRS))
def test_degenerate_pairs_give_finite_values_and_gradients(case: str, dtype: torch.dtype) -> None:
    pred_values, truth_values = DEGENERATE_PAIRS[case]
    pred = torch.tensor([pred_values], dtype=dtype, requires_grad=True)
    truth = torch.tensor([truth_values], dtype=dtype, requires_grad=True)
    giou = hourglass_giou(pred, truth)
    area = convex_intersection_area(rectangle_vertices(pred), rectangle_vertices(truth))
    (giou.sum() + area.sum()).backward()
    assert torch.isfinite(giou).all()
    assert torch.isfinite(area).all()
    assert pred.grad is not None
    assert truth.grad is not None
    assert torch.isfinite(pred.grad).all()
    assert torch.isfinite(truth.grad).all()
    assert -1.0 <= giou.item() <= 0.5 + 1e-6


@pytest.mark.parametrize(
    ("case", "expected_area"),
    [
        ("identical", 800.0),
        ("touching_at_an_edge", 0.0),
        ("touching_at_a_corner", 0.0),
        ("fully_contained", 50.0),
        ("parallel_edges_overlapping", 500.0),
        ("parallel_edges_shifted_across", 600.0),
        ("disjoint", 0.0),
    ],
)
def test_degenerate_rectangle_pairs_have_the_exact_intersection_area(case: str, expected_area: float) -> None:
    pred_values, truth_values = DEGENERATE_PAIRS[case]
    first = rectangle_vertices(torch.tensor([pred_values], dtype=torch.float64))
    second = rectangle_vertices(torch.tensor([truth_values], dtype=torch.float64))
    assert convex_intersection_area(first, second).item() == pytest.approx(expected_area, abs=1e-6)


# --- the loss --------------------------------------------------------------------------------

TRUTH = GraspRectangle(center_x=32.0, center_y=30.0, angle_rad=0.3, opening_px=30.0, jaw_px=12.0)


def _truth_tensor(rects: list[GraspRectangle]) -> torch.Tensor:
    rows = [[r.center_x, r.center_y, r.angle_rad, r.opening_px, r.jaw_px] for r in rects]
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, 5)


def _batch(rect_sets: list[list[GraspRectangle]]) -> tuple[tuple[torch.Tensor, ...], list[torch.Tensor]]:
    maps = [make_targets(rects, SIZE, SIZE) for rects in rect_sets]
    targets = tuple(torch.from_numpy(np.stack([m[i] for m in maps]))[:, None] for i in range(4))
    return targets, [_truth_tensor(rects) for rects in rect_sets]


def _misaligned_prediction(targets: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """Targets with the angle turned by 0.4 rad and the opening shrunk, as leaf tensors."""
    quality, cos2, sin2, width = targets
    angle2 = torch.atan2(sin2, cos2) + 0.8
    generator = torch.Generator().manual_seed(6)
    noisy_quality = quality + 0.01 * torch.rand(quality.shape, generator=generator)
    maps = (noisy_quality, torch.cos(angle2), torch.sin(angle2), width * 0.7 + 0.05)
    return tuple(m.clone().requires_grad_() for m in maps)


def test_loss_terms_are_scalars_and_total_is_their_weighted_sum() -> None:
    targets, truth = _batch([[TRUTH], [TRUTH]])
    prediction = _misaligned_prediction(targets)
    config = LossConfig(giou_weight=2.0, angle_weight=3.0)
    terms = aegdn_loss(prediction, targets, truth, config)
    assert isinstance(terms, LossTerms)
    assert all(term.shape == () for term in terms)
    expected = terms.quality + 3.0 * (terms.cos2 + terms.sin2) + terms.width + 2.0 * terms.giou
    torch.testing.assert_close(terms.total, expected)
    assert terms.giou > 0.0
    assert terms.cos2 > 0.0


def test_the_angle_weight_scales_only_the_angle_gradient() -> None:
    targets, truth = _batch([[TRUTH]])
    gradients = {}
    for weight in (1.0, 3.0):
        prediction = _misaligned_prediction(targets)
        aegdn_loss(prediction, targets, truth, LossConfig(hourglass=False, angle_weight=weight)).total.backward()
        gradients[weight] = [m.grad.clone() for m in prediction]
    for index in (1, 2):  # cos 2θ, sin 2θ
        torch.testing.assert_close(gradients[3.0][index], 3.0 * gradients[1.0][index])
    for index in (0, 3):  # quality, width
        torch.testing.assert_close(gradients[3.0][index], gradients[1.0][index])


def test_loss_of_perfect_maps_has_zero_regression_terms() -> None:
    targets, truth = _batch([[TRUTH]])
    terms = aegdn_loss(targets, targets, truth, LossConfig())
    assert terms.quality == 0.0
    assert terms.cos2 == 0.0
    assert terms.sin2 == 0.0
    assert terms.width == 0.0


def test_loss_gradient_reaches_angle_and_width_maps_at_the_sampled_pixels() -> None:
    targets, truth = _batch([[TRUTH]])
    prediction = _misaligned_prediction(targets)
    samples = 5
    terms = aegdn_loss(prediction, targets, truth, LossConfig(samples_per_image=samples))
    terms.giou.backward()

    quality = prediction[0].detach().flatten()
    positive = targets[0].flatten() > 0.5
    expected = torch.topk(torch.where(positive, quality, -math.inf), samples).indices
    for grad_map in (prediction[1].grad, prediction[2].grad, prediction[3].grad):
        assert grad_map is not None
        flat = grad_map.flatten()
        assert torch.isfinite(flat).all()
        assert set(torch.nonzero(flat).flatten().tolist()) == set(expected.tolist())
    # Sampling uses the quality only to rank pixels, so no GIoU gradient flows into it.
    assert prediction[0].grad is None or not prediction[0].grad.any()


def test_loss_pairs_each_sample_with_the_best_matching_truth() -> None:
    far = GraspRectangle(center_x=5.0, center_y=60.0, angle_rad=-1.0, opening_px=20.0, jaw_px=8.0)
    targets, truth_near = _batch([[TRUTH]])
    prediction = _misaligned_prediction(targets)
    both = [_truth_tensor([far, TRUTH])]
    alone = aegdn_loss(prediction, targets, truth_near, LossConfig()).giou
    paired = aegdn_loss(prediction, targets, both, LossConfig()).giou
    torch.testing.assert_close(paired, alone)


def test_images_without_rectangles_or_positive_pixels_add_no_giou_samples() -> None:
    targets, truth = _batch([[TRUTH], []])
    prediction = _misaligned_prediction(targets)
    with_empty = aegdn_loss(prediction, targets, truth, LossConfig()).giou
    single = aegdn_loss(tuple(m[:1] for m in prediction), tuple(t[:1] for t in targets), truth[:1], LossConfig()).giou
    torch.testing.assert_close(with_empty, single)


def test_batch_without_any_sample_has_a_zero_giou_term_that_still_backpropagates() -> None:
    targets, truth = _batch([[], []])
    prediction = _misaligned_prediction(targets)
    terms = aegdn_loss(prediction, targets, truth, LossConfig())
    assert terms.giou.item() == 0.0
    assert terms.giou.requires_grad
    terms.total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in prediction)


def test_hourglass_off_gives_an_exact_zero_giou_term_and_total_equal_to_the_mse_sum() -> None:
    targets, truth = _batch([[TRUTH], [TRUTH]])
    prediction = _misaligned_prediction(targets)
    terms = aegdn_loss(prediction, targets, truth, LossConfig(hourglass=False))
    assert terms.giou.item() == 0.0
    mse_sum = sum(torch.nn.functional.mse_loss(p, t) for p, t in zip(prediction, targets, strict=True))
    assert terms.total.item() == pytest.approx(mse_sum.item(), rel=1e-6)
    torch.testing.assert_close(terms.total, terms.quality + terms.cos2 + terms.sin2 + terms.width, rtol=0, atol=0)


def test_zero_angle_maps_give_finite_gradients() -> None:
    targets, truth = _batch([[TRUTH]])
    prediction = tuple(
        torch.zeros_like(t).requires_grad_() if i in (1, 2) else t.clone().requires_grad_()
        for i, t in enumerate(targets)
    )
    aegdn_loss(prediction, targets, truth, LossConfig()).total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in prediction)


def test_loss_decodes_width_with_the_configured_scale() -> None:
    targets, truth = _batch([[TRUTH]])
    exact = aegdn_loss(targets, targets, truth, LossConfig(width_scale_px=WIDTH_SCALE_PX)).giou
    doubled = aegdn_loss(targets, targets, truth, LossConfig(width_scale_px=2 * WIDTH_SCALE_PX)).giou
    assert doubled > exact


# --- input checks ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("giou_weight", -1.0, "giou_weight"),
        ("giou_weight", math.nan, "giou_weight"),
        ("angle_weight", -2.0, "angle_weight"),
        ("samples_per_image", 0, "samples_per_image"),
        ("width_scale_px", 0.0, "width_scale_px"),
        ("jaw_to_opening_ratio", -0.5, "jaw_to_opening_ratio"),
    ],
)
def test_loss_config_rejects_invalid_values(field: str, value: float, message: str) -> None:
    with pytest.raises(InputError, match=message):
        LossConfig(**{field: value})


def test_loss_rejects_a_wrong_number_of_maps() -> None:
    targets, truth = _batch([[TRUTH]])
    with pytest.raises(InputError, match="must be 4 maps"):
        aegdn_loss(targets[:3], targets, truth, LossConfig())


def test_loss_rejects_maps_that_are_not_single_channel_batches() -> None:
    targets, truth = _batch([[TRUTH]])
    flat = tuple(t[:, 0] for t in targets)
    with pytest.raises(InputError, match=r"\[N, 1, H, W\]"):
        aegdn_loss(flat, targets, truth, LossConfig())


def test_loss_rejects_maps_of_different_shapes_within_one_tuple() -> None:
    targets, truth = _batch([[TRUTH]])
    mixed = (targets[0], targets[1], targets[2], targets[3][..., :-1])
    with pytest.raises(InputError, match="differ in shape"):
        aegdn_loss(mixed, targets, truth, LossConfig())


def test_loss_rejects_prediction_and_targets_of_different_shapes() -> None:
    targets, truth = _batch([[TRUTH]])
    cropped = tuple(t[..., :-1] for t in targets)
    with pytest.raises(InputError, match=r"prediction .* and targets .* differ"):
        aegdn_loss(cropped, targets, truth, LossConfig())


def test_loss_rejects_a_truth_list_of_the_wrong_length() -> None:
    targets, truth = _batch([[TRUTH]])
    with pytest.raises(InputError, match="2 truth rectangle sets for a batch of 1"):
        aegdn_loss(targets, targets, truth * 2, LossConfig())


def test_loss_rejects_truth_rectangles_of_the_wrong_shape() -> None:
    targets, _ = _batch([[TRUTH]])
    with pytest.raises(InputError, match=r"must be \[M, 5\]"):
        aegdn_loss(targets, targets, [torch.zeros(2, 4)], LossConfig())


def test_pose_terms_can_be_limited_to_the_labelled_grasp_pixels() -> None:
    size = 24
    quality_t = torch.zeros(1, 1, size, size)
    quality_t[0, 0, 10:14, 10:14] = 1.0
    targets = (quality_t, torch.ones(1, 1, size, size), torch.zeros(1, 1, size, size), torch.zeros(1, 1, size, size))
    targets[3][0, 0, 10:14, 10:14] = 0.3
    # Right on the grasp pixels, wrong everywhere else.
    prediction = [t.clone() for t in targets]
    prediction[1][0, 0, :5] = -1.0
    prediction[3][0, 0, :5] = 0.9
    truths = [torch.tensor([[11.5, 11.5, 0.0, 45.0, 22.5]])]
    whole = aegdn_loss(prediction, targets, truths, LossConfig(hourglass=False))
    on_grasps = aegdn_loss(prediction, targets, truths, LossConfig(hourglass=False, pose_loss_on_grasps_only=True))
    assert whole.cos2.item() > 0.1
    assert whole.width.item() > 0.1
    assert on_grasps.cos2.item() == 0.0
    assert on_grasps.width.item() == 0.0
    assert on_grasps.quality.item() == whole.quality.item()
    # Wrong on a grasp pixel counts, averaged over the grasp pixels only.
    prediction[3][0, 0, 10, 10] = 1.3
    on_grasps = aegdn_loss(prediction, targets, truths, LossConfig(hourglass=False, pose_loss_on_grasps_only=True))
    assert on_grasps.width.item() == pytest.approx(1.0 / 16)


def test_a_weakly_graded_label_still_counts_as_a_grasp_pixel_for_the_pose_terms() -> None:
    size = 24
    quality_t = torch.zeros(1, 1, size, size)
    quality_t[0, 0, 10:14, 10:14] = 0.25  # one held run of four
    targets = (quality_t, torch.ones(1, 1, size, size), torch.zeros(1, 1, size, size), torch.zeros(1, 1, size, size))
    prediction = [t.clone() for t in targets]
    prediction[3][0, 0, 10, 10] = 1.0
    truths = [torch.tensor([[11.5, 11.5, 0.0, 45.0, 22.5]])]
    on_grasps = aegdn_loss(prediction, targets, truths, LossConfig(hourglass=False, pose_loss_on_grasps_only=True))
    assert on_grasps.width.item() == pytest.approx(1.0 / 16)
