"""The opening fit of aegdn_core.grasp_checks: a grasp centred on, and opened to, what the depth image shows."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.errors import InputError
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.grasp_checks import GraspCheckConfig, apply_grasp_checks, fit_opening, support_plane

INTRINSICS = CameraIntrinsics(fx=433.0, fy=433.0, cx=319.5, cy=239.5, width=640, height=480)
TABLE_DEPTH_M = 0.5
BOX_HEIGHT_M = 0.04
BOX_TOP_DEPTH_M = TABLE_DEPTH_M - BOX_HEIGHT_M
PX_PER_M_AT_TOP = INTRINSICS.fx / BOX_TOP_DEPTH_M  # about 0.94 px per mm
CENTRE = (320, 240)
FIT = GraspCheckConfig(fit_opening=True)
CLEARANCE_M = FIT.fit_clearance_m


def px(length_m: float) -> int:
    return round(length_m * PX_PER_M_AT_TOP)


def box_scene(
    width_m: float, depth_extent_m: float = 0.05, offset_m: float = 0.0, height_m: float = BOX_HEIGHT_M
) -> np.ndarray:
    """A box ``width_m`` along image x and ``depth_extent_m`` along y, its centre ``offset_m`` right of CENTRE."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    return raise_box(depth, width_m, depth_extent_m, offset_m, height_m)


def raise_box(depth: np.ndarray, width_m: float, extent_m: float, offset_m: float, height_m: float) -> np.ndarray:
    x0 = CENTRE[0] + px(offset_m) - px(width_m) // 2
    y0 = CENTRE[1] - px(extent_m) // 2
    depth[y0 : y0 + px(extent_m), x0 : x0 + px(width_m)] = TABLE_DEPTH_M - height_m
    return depth


def grasp_at(x: float, opening_m: float, angle_rad: float = 0.0, y: float = CENTRE[1]) -> DetectedGrasp:
    return DetectedGrasp(GraspRectangle(x, y, angle_rad, opening_m * PX_PER_M_AT_TOP, 20.0), 0.7)


def fitted(depth: np.ndarray, grasp: DetectedGrasp, config: GraspCheckConfig = FIT):
    (result,) = apply_grasp_checks([grasp], depth, INTRINSICS, config)
    return result


def test_a_narrow_off_centre_grasp_is_centred_on_the_box_and_opened_past_it() -> None:
    depth = box_scene(0.04)
    result = fitted(depth, grasp_at(CENTRE[0] + px(0.012), opening_m=0.005))
    assert not result.rejected
    rect = result.grasp.rectangle
    assert rect.center_x == pytest.approx(CENTRE[0] - 0.5, abs=1.0)  # the box spans pixels 301 to 338
    assert rect.center_y == CENTRE[1]
    assert rect.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.04 + 2 * CLEARANCE_M, abs=0.0015)
    assert result.grasp.quality == 0.7


def test_a_too_wide_opening_shrinks_to_the_object() -> None:
    result = fitted(box_scene(0.02), grasp_at(CENTRE[0], opening_m=0.075))
    assert result.grasp.rectangle.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.02 + 2 * CLEARANCE_M, abs=0.0015)


def test_an_object_wider_than_the_stroke_along_the_closing_line_rejects_the_grasp() -> None:
    result = fitted(box_scene(0.10), grasp_at(CENTRE[0], opening_m=0.05))
    assert result.rejected
    assert "wider than the gripper opens (80 mm)" in result.reason


def test_a_bottle_lying_down_wider_than_the_stroke_below_its_top_is_gripped_nearer_the_top() -> None:
    """An elliptic body 95 mm across and 58 mm tall (a mustard bottle on its side): 90 mm wide where the
    fingertips close, 20 mm below its top, but 53 mm wide 5 mm below it, where the pads hold it."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    half_width_m, half_height_m = 0.0475, 0.029
    for column in range(INTRINSICS.width):
        x_m = (column - CENTRE[0]) / PX_PER_M_AT_TOP
        if abs(x_m) < half_width_m:
            height_m = half_height_m * (1.0 + math.sqrt(1.0 - (x_m / half_width_m) ** 2))
            depth[CENTRE[1] - 60 : CENTRE[1] + 60, column] = TABLE_DEPTH_M - height_m
    grasp = grasp_at(CENTRE[0], opening_m=0.03)
    result = fitted(depth, grasp)
    top_depth_m = TABLE_DEPTH_M - 2 * half_height_m
    assert not result.rejected
    assert result.grasp.rectangle.opening_px * top_depth_m / INTRINSICS.fx == pytest.approx(0.08, abs=0.001)
    plane = support_plane(depth, INTRINSICS)
    fit = fit_opening(grasp, depth, plane, plane.height_map(depth, INTRINSICS), top_depth_m, INTRINSICS, FIT)
    assert fit is not None
    assert fit.extent_m > 0.085
    narrow = GraspCheckConfig(fit_opening=True, fit_pinch_depth_m=0.02)  # the pads meet it at the fingertips
    assert fitted(depth, grasp, narrow).rejected


def test_the_same_box_is_fitted_across_its_narrow_side() -> None:
    """The closing axis is (cos a, -sin a) on screen: at a quarter turn it runs along image y, 5 cm of box."""
    result = fitted(box_scene(0.10, depth_extent_m=0.05), grasp_at(CENTRE[0], opening_m=0.02, angle_rad=math.pi / 2))
    assert not result.rejected
    assert result.grasp.rectangle.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.05 + 2 * CLEARANCE_M, abs=0.0015)
    assert result.grasp.rectangle.center_x == CENTRE[0]


def test_a_depth_hole_within_the_gap_is_bridged_but_a_separate_object_is_not_taken_in() -> None:
    depth = box_scene(0.04)
    depth[:, CENTRE[0] - 1 : CENTRE[0] + 1] = np.nan  # a 2 px seam of missing depth across the box
    raise_box(depth, 0.02, 0.05, offset_m=0.04, height_m=BOX_HEIGHT_M)  # 1 cm of table between the two
    result = fitted(depth, grasp_at(CENTRE[0] - px(0.01), opening_m=0.01))
    assert result.grasp.rectangle.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.04 + 2 * CLEARANCE_M, abs=0.0015)


def test_material_below_the_fingertips_is_not_part_of_the_extent() -> None:
    """The fingers close 2 cm below the box top: a 1 cm plate the box stands beside is passed over."""
    depth = box_scene(0.07, height_m=0.01)
    raise_box(depth, 0.03, 0.05, offset_m=0.0, height_m=BOX_HEIGHT_M)
    result = fitted(depth, grasp_at(CENTRE[0], opening_m=0.06))
    assert result.grasp.rectangle.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.03 + 2 * CLEARANCE_M, abs=0.0015)


def oblique_box_scene(left_m: float, right_m: float) -> np.ndarray:
    """A box long along y, spanning camera x from ``left_m`` to ``right_m`` (> 0), rendered by casting each
    column's ray: the camera sees its top and, from the side, its left wall."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    top_depth_m = TABLE_DEPTH_M - BOX_HEIGHT_M
    for column in range(INTRINSICS.width):
        slope = (column - INTRINSICS.cx) / INTRINSICS.fx
        if slope <= 0.0:
            continue
        if left_m <= slope * top_depth_m <= right_m:
            hit_m = top_depth_m
        elif slope * top_depth_m < left_m <= slope * TABLE_DEPTH_M:
            hit_m = left_m / slope  # on the wall facing the camera
        else:
            continue
        depth[CENTRE[1] - 30 : CENTRE[1] + 30, column] = hit_m
    return depth


def test_a_wall_seen_from_the_side_does_not_widen_the_extent() -> None:
    """The wall's pixels lie 8 mm of image (at the top's scale) left of the top; their points lie under its edge."""
    left_m, right_m = 0.20, 0.24
    depth = oblique_box_scene(left_m, right_m)
    top_depth_m = TABLE_DEPTH_M - BOX_HEIGHT_M
    centre_x = INTRINSICS.cx + (left_m + right_m) / 2 * INTRINSICS.fx / top_depth_m
    plane = support_plane(depth, INTRINSICS)
    heights = plane.height_map(depth, INTRINSICS)
    fit = fit_opening(grasp_at(centre_x, 0.02), depth, plane, heights, top_depth_m, INTRINSICS, FIT)
    assert fit is not None
    assert fit.extent_m == pytest.approx(right_m - left_m, abs=0.0015)
    assert (fit.start_m + fit.end_m) / 2 == pytest.approx(0.0, abs=0.001)


def test_a_grasp_with_nothing_between_its_fingers_is_left_as_it_came() -> None:
    grasp = grasp_at(CENTRE[0] + px(0.1), opening_m=0.03)
    result = fitted(box_scene(0.04), grasp)
    assert result.grasp is grasp
    assert not result.rejected


def test_a_grasp_the_fit_left_alone_is_the_same_object_and_others_are_new() -> None:
    """The pipeline re-locates exactly the grasps whose object changed."""
    depth = box_scene(0.04)
    on_table = grasp_at(CENTRE[0] + px(0.12), opening_m=0.03)
    on_box = grasp_at(CENTRE[0], opening_m=0.01)
    first, second = apply_grasp_checks([on_table, on_box], depth, INTRINSICS, FIT)
    assert first.grasp is on_table
    assert second.grasp is not on_box


@settings(max_examples=40, deadline=None)
@given(
    width_m=st.floats(0.01, 0.07),
    start_fraction=st.floats(0.05, 0.95),
    opening_m=st.floats(0.0, 0.08),
)
def test_any_box_narrower_than_the_stroke_is_spanned_from_any_point_on_it(
    width_m: float, start_fraction: float, opening_m: float
) -> None:
    depth = box_scene(width_m)
    left_px = CENTRE[0] - px(width_m) // 2
    x = left_px + start_fraction * (px(width_m) - 1)
    rect = fitted(depth, grasp_at(x, opening_m)).grasp.rectangle
    assert rect.opening_px == pytest.approx(px(width_m) + 2 * CLEARANCE_M * PX_PER_M_AT_TOP, abs=1.5)
    assert rect.center_x == pytest.approx(left_px + (px(width_m) - 1) / 2, abs=1.0)


def test_fit_opening_alone_reports_the_extent_in_metres() -> None:
    depth = box_scene(0.05)
    plane = support_plane(depth, INTRINSICS)
    heights = plane.height_map(depth, INTRINSICS)
    fit = fit_opening(grasp_at(CENTRE[0], 0.02), depth, plane, heights, BOX_TOP_DEPTH_M, INTRINSICS, FIT)
    assert fit is not None
    assert not fit.too_wide
    assert fit.extent_m == pytest.approx(0.05, abs=0.0015)


@pytest.mark.parametrize("name", ["fit_clearance_m", "fit_gap_m", "fit_pinch_depth_m"])
def test_bad_fit_settings_name_the_field(name: str) -> None:
    with pytest.raises(InputError, match=rf"GraspCheckConfig\.{name} must be"):
        GraspCheckConfig(**{name: -0.001})  # type: ignore[arg-type]


def test_fit_opening_must_be_a_bool() -> None:
    with pytest.raises(InputError, match=r"GraspCheckConfig\.fit_opening must be a bool"):
        GraspCheckConfig(fit_opening="yes")  # type: ignore[arg-type]


def test_the_fit_turns_an_oblique_grasp_across_the_narrow_side_of_a_long_box() -> None:
    """A box 10 cm along x and 4 cm along y; closing at 60 degrees it measures 4 / sin 60 = 46 mm, at 90
    degrees (a turn of 30) 40 mm."""
    depth = box_scene(0.10, depth_extent_m=0.04)
    oblique = grasp_at(CENTRE[0], opening_m=0.02, angle_rad=math.radians(60.0))
    kept = fitted(depth, oblique).grasp.rectangle
    assert math.degrees(kept.angle_rad) == pytest.approx(60.0)
    turned = fitted(depth, oblique, GraspCheckConfig(fit_opening=True, fit_turn_max_deg=45.0)).grasp.rectangle
    assert math.degrees(turned.angle_rad) == pytest.approx(90.0)
    assert turned.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.04 + 2 * CLEARANCE_M, abs=0.0015)


def test_a_grasp_along_a_box_too_long_to_grip_is_turned_instead_of_rejected() -> None:
    along = grasp_at(CENTRE[0], opening_m=0.05)
    depth = box_scene(0.10, depth_extent_m=0.04)
    assert fitted(depth, along).rejected
    result = fitted(depth, along, GraspCheckConfig(fit_opening=True, fit_turn_max_deg=90.0))
    assert not result.rejected
    assert abs(math.degrees(result.grasp.rectangle.angle_rad)) == pytest.approx(90.0)


def test_a_turn_that_gains_less_than_the_minimum_keeps_the_predicted_angle() -> None:
    """Across a round can every direction is as narrow: no turn wins."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    rows, columns = np.indices(depth.shape)
    depth[np.hypot(rows - CENTRE[1], columns - CENTRE[0]) <= px(0.03)] = BOX_TOP_DEPTH_M
    grasp = grasp_at(CENTRE[0], opening_m=0.02, angle_rad=math.radians(20.0))
    rect = fitted(depth, grasp, GraspCheckConfig(fit_opening=True, fit_turn_max_deg=90.0)).grasp.rectangle
    assert math.degrees(rect.angle_rad) == pytest.approx(20.0)


@pytest.mark.parametrize(
    ("values", "name"),
    [({"fit_turn_max_deg": 91.0}, "fit_turn_max_deg"), ({"fit_turn_step_deg": 0.0}, "fit_turn_step_deg")],
)
def test_bad_turn_settings_name_the_field(values: dict[str, float], name: str) -> None:
    with pytest.raises(InputError, match=rf"GraspCheckConfig\.{name} must be"):
        GraspCheckConfig(**values)  # type: ignore[arg-type]


SLIDE = GraspCheckConfig(fit_opening=True, fit_slide_max_m=0.04)


def waisted_scene(lobe_m: float, waist_m: float) -> np.ndarray:
    """A lying bottle seen from above: two lobes ``lobe_m`` across (along x), 55 mm long (along y), joined by a
    waist ``waist_m`` across and 30 mm long centred on CENTRE."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    top = TABLE_DEPTH_M - BOX_HEIGHT_M
    rows, columns = np.indices(depth.shape)
    along_m = (rows - CENTRE[1]) / PX_PER_M_AT_TOP
    across_m = np.abs(columns - CENTRE[0] + 0.5) / PX_PER_M_AT_TOP
    lobes = (np.abs(along_m) >= 0.015) & (np.abs(along_m) <= 0.07) & (across_m <= lobe_m / 2)
    waist = (np.abs(along_m) < 0.015) & (across_m <= waist_m / 2)
    depth[lobes | waist] = top
    return depth


def test_the_fit_slides_a_grasp_on_a_lobe_into_the_waist() -> None:
    depth = waisted_scene(lobe_m=0.07, waist_m=0.045)
    on_the_lobe = grasp_at(CENTRE[0], opening_m=0.05, y=CENTRE[1] - px(0.03))
    kept = fitted(depth, on_the_lobe).grasp.rectangle
    assert kept.center_y == on_the_lobe.rectangle.center_y
    assert kept.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.07 + 2 * CLEARANCE_M, abs=0.0015)
    slid = fitted(depth, on_the_lobe, SLIDE).grasp.rectangle
    assert abs(slid.center_y - CENTRE[1]) <= px(0.005)
    assert slid.center_x == pytest.approx(CENTRE[0] - 0.5, abs=1.0)
    assert slid.opening_px / PX_PER_M_AT_TOP == pytest.approx(0.045 + 2 * CLEARANCE_M, abs=0.0015)
    assert math.degrees(slid.angle_rad) == pytest.approx(0.0)


def test_a_waist_that_gains_less_than_the_minimum_is_not_slid_into() -> None:
    depth = waisted_scene(lobe_m=0.07, waist_m=0.067)
    on_the_lobe = grasp_at(CENTRE[0], opening_m=0.05, y=CENTRE[1] - px(0.03))
    assert fitted(depth, on_the_lobe, SLIDE).grasp.rectangle.center_y == on_the_lobe.rectangle.center_y


def test_a_shape_that_only_narrows_towards_its_edge_is_not_slid() -> None:
    """On a round can 70 mm across, 20 mm off its centre: every slide outwards is narrower, but nothing farther
    on is wider again, so it is no waist; a grip there would squeeze the can out. The pads, 20 mm wide, reach
    to 10 mm off the centre, where the can is 2 sqrt(35² - 10²) = 67 mm across."""
    depth = np.full((INTRINSICS.height, INTRINSICS.width), TABLE_DEPTH_M)
    rows, columns = np.indices(depth.shape)
    depth[np.hypot(rows - CENTRE[1], columns - CENTRE[0]) <= px(0.035)] = BOX_TOP_DEPTH_M
    off_centre = grasp_at(CENTRE[0], opening_m=0.05, y=CENTRE[1] + px(0.02))
    rect = fitted(depth, off_centre, SLIDE).grasp.rectangle
    assert rect.center_y == off_centre.rectangle.center_y
    assert rect.opening_px / PX_PER_M_AT_TOP == pytest.approx(2 * math.sqrt(0.035**2 - 0.01**2) + 0.01, abs=0.002)


@pytest.mark.parametrize(
    ("values", "name"),
    [({"fit_slide_max_m": 0.2}, "fit_slide_max_m"), ({"fit_slide_step_m": 0.0}, "fit_slide_step_m")],
)
def test_bad_slide_settings_name_the_field(values: dict[str, float], name: str) -> None:
    with pytest.raises(InputError, match=rf"GraspCheckConfig\.{name} must be"):
        GraspCheckConfig(**values)  # type: ignore[arg-type]
