"""Tests of the Jacquard reader and grasp-file writer, on files made here and on a real Jacquard object."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.datasets import (
    JACQUARD_INTRINSICS,
    GraspDataset,
    GraspSample,
    JacquardDataset,
    grades_path,
    read_depth_tiff,
    read_grasp_grades,
    read_jacquard_grasps,
    write_grasp_grades,
    write_jacquard_grasps,
)
from aegdn_core.errors import DatasetError
from aegdn_core.grasp import GraspRectangle, wrap_angle

REAL_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real"
REAL_JACQUARD = REAL_DATA / "jacquard"
REAL_HASH = "1a9fa4c269cfcc1b738e43095496b061"
REAL_OBJECT = REAL_JACQUARD / REAL_HASH
JACQUARD_SHAPE_HW = (1024, 1024)
STEREO_INVALID = -1.0
# How far along the jaw (across the grasp axis) a point still lies on the grasped part.
ALONG_JAW_PX = 30.0
# Beyond the fingertips, along the grasp axis, as a fraction of the opening.
BEYOND_FINGERS = 0.6


def real_object() -> Path:
    if not REAL_OBJECT.is_dir():
        pytest.skip(f"real Jacquard object not found at {REAL_OBJECT}")
    return REAL_OBJECT


def grasp_file(view: int) -> Path:
    return real_object() / f"{view}_{REAL_HASH}_grasps.txt"


def write_view(folder: Path, view: int, object_hash: str, lines: list[str]) -> str:
    """A tiny Jacquard view (6×6) with perfect and stereo depth; returns its sample id."""
    folder.mkdir(parents=True, exist_ok=True)
    prefix = f"{view}_{object_hash}"
    (folder / f"{prefix}_grasps.txt").write_text("\n".join(lines) + "\n")
    cv2.imwrite(str(folder / f"{prefix}_RGB.png"), np.zeros((6, 6, 3), np.uint8))
    cv2.imwrite(str(folder / f"{prefix}_perfect_depth.tiff"), np.full((6, 6), 1.5, np.float32))
    stereo = np.full((6, 6), 1.5, np.float32)
    stereo[0, 0] = STEREO_INVALID
    cv2.imwrite(str(folder / f"{prefix}_stereo_depth.tiff"), stereo)
    return prefix


def fraction_on_mask(mask: np.ndarray, points: list[np.ndarray]) -> float:
    return float(np.mean([mask[round(p[1]), round(p[0])] > 0 for p in points]))


# --- grasp files -------------------------------------------------------------------------------


def test_grasp_line_gives_centre_sizes_and_the_angle_with_flipped_sign(tmp_path: Path) -> None:
    path = tmp_path / "0_x_grasps.txt"
    path.write_text("100.5;200.25;30;40;10\r\n")
    [rect] = read_jacquard_grasps(path)
    assert (rect.center_x, rect.center_y) == (100.5, 200.25)
    assert rect.angle_rad == pytest.approx(-math.pi / 6)
    assert (rect.opening_px, rect.jaw_px) == (40.0, 10.0)


def test_line_with_four_fields_is_an_error_naming_the_line(tmp_path: Path) -> None:
    path = tmp_path / "g.txt"
    path.write_text("1;2;3;4;5\n1;2;3;4\n")
    with pytest.raises(DatasetError, match=r"g\.txt:2: expected 'x;y;theta;w;h'"):
        read_jacquard_grasps(path)


def test_line_with_a_word_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "g.txt"
    path.write_text("1;2;three;4;5\n")
    with pytest.raises(DatasetError, match=r"g\.txt:1: expected"):
        read_jacquard_grasps(path)


def test_missing_grasp_file_is_a_dataset_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="cannot read Jacquard grasp file"):
        read_jacquard_grasps(tmp_path / "absent.txt")


def test_written_grasps_read_back_within_a_thousandth(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    rects = [
        GraspRectangle(*rng.uniform(0, 1024, 2), rng.uniform(-math.pi, math.pi), *rng.uniform(1, 150, 2))
        for _ in range(50)
    ] + [GraspRectangle(10.0, 20.0, -math.pi / 2, 30.0, 8.0)]
    path = tmp_path / "round.txt"
    write_jacquard_grasps(path, rects)
    back = read_jacquard_grasps(path)
    assert len(back) == len(rects)
    for original, read in zip(rects, back, strict=True):
        assert (read.center_x, read.center_y) == pytest.approx((original.center_x, original.center_y), abs=1e-3)
        assert (read.opening_px, read.jaw_px) == pytest.approx((original.opening_px, original.jaw_px), abs=1e-3)
        assert abs(wrap_angle(read.angle_rad - original.angle_rad)) < math.radians(1e-3)


def test_written_line_uses_the_jacquard_angle_sign(tmp_path: Path) -> None:
    path = tmp_path / "one.txt"
    write_jacquard_grasps(path, [GraspRectangle(1.0, 2.0, math.radians(25.0), 30.0, 6.0)])
    x, y, theta, w, h = (float(v) for v in path.read_text().strip().split(";"))
    assert (x, y, theta, w, h) == pytest.approx((1.0, 2.0, -25.0, 30.0, 6.0))


def test_zero_angle_is_written_without_a_minus_sign(tmp_path: Path) -> None:
    path = tmp_path / "zero.txt"
    write_jacquard_grasps(path, [GraspRectangle(1.0, 2.0, 0.0, 30.0, 6.0)])
    assert path.read_text().split(";")[2] == "0.00000"


def test_writing_a_non_finite_grasp_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="cannot write a non-finite grasp"):
        write_jacquard_grasps(tmp_path / "nan.txt", [GraspRectangle(math.nan, 2.0, 0.0, 30.0, 6.0)])


def test_writing_into_a_missing_folder_is_a_dataset_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="cannot write Jacquard grasp file"):
        write_jacquard_grasps(tmp_path / "absent" / "g.txt", [GraspRectangle(1.0, 2.0, 0.0, 30.0, 6.0)])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=1.0), max_size=40))
def test_grades_round_trip_within_their_written_decimals(grades: list[float]) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = grades_path(Path(folder) / "3_abc_grasps.txt")
        write_grasp_grades(path, grades)
        assert path.name == "3_abc_grades.txt"
        assert read_grasp_grades(path, len(grades)) == pytest.approx(grades, abs=5e-5)


@pytest.mark.parametrize("grade", [-0.01, 1.5, math.nan, math.inf])
def test_a_grade_outside_zero_to_one_is_refused_when_written_and_when_read(tmp_path: Path, grade: float) -> None:
    with pytest.raises(DatasetError, match=r"grade must lie in \[0, 1\]"):
        write_grasp_grades(tmp_path / "g_grades.txt", [0.5, grade])
    path = tmp_path / "h_grades.txt"
    path.write_text(f"0.5\n{grade}\n")
    with pytest.raises(DatasetError, match=r"h_grades.txt:2: a grasp grade must lie in \[0, 1\]"):
        read_grasp_grades(path, 2)


def test_a_grade_file_that_does_not_match_its_grasps_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "v_grades.txt"
    path.write_text("0.5\n0.25\n")
    with pytest.raises(DatasetError, match="has 2 grades for 3 grasps"):
        read_grasp_grades(path, 3)
    path.write_text("0.5\nhalf\n")
    with pytest.raises(DatasetError, match="expected a grade, got 'half'"):
        read_grasp_grades(path, 2)
    with pytest.raises(DatasetError, match="is not a grasp file"):
        grades_path(tmp_path / "v_RGB.png")


def test_a_sample_refuses_grades_that_do_not_fit_its_rectangles() -> None:
    image = np.zeros((4, 4, 3), np.uint8)
    depth = np.ones((4, 4), np.float32)
    rect = GraspRectangle(1.0, 1.0, 0.0, 2.0, 1.0)
    with pytest.raises(DatasetError, match="2 grades for 1 rectangles"):
        GraspSample(image, depth, (rect,), "o", "s", grades=(0.5, 0.5))
    with pytest.raises(DatasetError, match=r"grades must lie in \[0, 1\]"):
        GraspSample(image, depth, (rect,), "o", "s", grades=(1.25,))


# --- the dataset on files made here ------------------------------------------------------------


def test_dataset_names_samples_by_view_and_objects_by_folder(tmp_path: Path) -> None:
    write_view(tmp_path / "bbb", 1, "bbb", ["1;2;3;4;5"])
    write_view(tmp_path / "aaa", 0, "aaa", ["1;2;3;4;5", "1;2;3;4;6"])
    write_view(tmp_path / "bbb", 0, "bbb", ["1;2;3;4;5"])
    dataset = JacquardDataset(tmp_path)
    assert isinstance(dataset, GraspDataset)
    assert dataset.sample_ids == ("0_aaa", "0_bbb", "1_bbb")
    assert dataset.object_ids == ("aaa", "bbb", "bbb")
    assert len(dataset.load(0).rectangles) == 2


def test_stereo_depth_turns_minus_one_into_nan_and_perfect_depth_is_whole(tmp_path: Path) -> None:
    write_view(tmp_path / "aaa", 0, "aaa", ["1;2;3;4;5"])
    stereo = JacquardDataset(tmp_path, depth="stereo").load(0).depth_m
    assert np.isnan(stereo[0, 0])
    assert np.isnan(stereo).sum() == 1
    assert np.isfinite(JacquardDataset(tmp_path, depth="perfect").load(0).depth_m).all()


def test_unknown_depth_kind_is_a_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="depth must be one of"):
        JacquardDataset(tmp_path, depth="lidar")  # type: ignore[arg-type]


def test_missing_stereo_depth_is_named_when_the_dataset_opens(tmp_path: Path) -> None:
    prefix = write_view(tmp_path / "aaa", 0, "aaa", ["1;2;3;4;5"])
    (tmp_path / "aaa" / f"{prefix}_stereo_depth.tiff").unlink()
    JacquardDataset(tmp_path, depth="perfect")
    with pytest.raises(DatasetError, match=r"missing .*0_aaa_stereo_depth\.tiff"):
        JacquardDataset(tmp_path, depth="stereo")


def test_missing_colour_image_is_named_when_the_dataset_opens(tmp_path: Path) -> None:
    prefix = write_view(tmp_path / "aaa", 0, "aaa", ["1;2;3;4;5"])
    (tmp_path / "aaa" / f"{prefix}_RGB.png").unlink()
    with pytest.raises(DatasetError, match=r"missing .*0_aaa_RGB\.png"):
        JacquardDataset(tmp_path)


def test_root_without_views_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "notes_grasps.txt").write_text("")
    with pytest.raises(DatasetError, match=r"no <view>_<hash>_grasps\.txt files"):
        JacquardDataset(tmp_path)


def test_root_that_is_not_a_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="is not a folder"):
        JacquardDataset(tmp_path / "absent")


def test_index_outside_the_dataset_is_an_index_error(tmp_path: Path) -> None:
    write_view(tmp_path / "aaa", 0, "aaa", ["1;2;3;4;5"])
    with pytest.raises(IndexError, match=r"sample index -1 outside"):
        JacquardDataset(tmp_path).load(-1)


# --- a real Jacquard object --------------------------------------------------------------------


def test_real_first_grasp_line_read_by_hand() -> None:
    path = grasp_file(0)
    assert path.read_text().split("\n")[0].strip() == "470.14815;253.89551;68.2615;25.5;25.6211"
    first = read_jacquard_grasps(path)[0]
    assert (first.center_x, first.center_y) == (470.14815, 253.89551)
    # 68.2615 degrees clockwise on screen is -1.19139 rad in our counter-clockwise convention.
    assert first.angle_rad == pytest.approx(-1.191388, abs=1e-6)
    assert (first.opening_px, first.jaw_px) == (25.5, 25.6211)


@pytest.mark.parametrize("view", [0, 1, 2])
def test_real_file_gives_one_rectangle_per_line_with_repeated_grasps_kept(view: int) -> None:
    path = grasp_file(view)
    lines = [line for line in path.read_text().split("\n") if line.strip()]
    rects = read_jacquard_grasps(path)
    assert len(rects) == len(lines)
    unique_grasps = {(r.center_x, r.center_y, r.angle_rad, r.opening_px) for r in rects}
    assert len(unique_grasps) < len(rects)
    jaws_of_first = {r.jaw_px for r in rects if (r.center_x, r.center_y) == (rects[0].center_x, rects[0].center_y)}
    assert len(jaws_of_first) > 1


@pytest.mark.parametrize("view", [0, 1, 2])
def test_real_grasps_straddle_the_object_only_with_the_flipped_angle_sign(view: int) -> None:
    """Along the jaw the points lie on the grasped bar; past the fingertips they lie off it."""
    mask = cv2.imread(str(real_object() / f"{view}_{REAL_HASH}_mask.png"), cv2.IMREAD_GRAYSCALE)
    rects = read_jacquard_grasps(grasp_file(view))

    def probes(angle_of: float) -> tuple[float, float]:
        along_jaw, beyond = [], []
        for rect in rects:
            angle = angle_of * rect.angle_rad
            axis = np.array([math.cos(angle), -math.sin(angle)])
            across = np.array([-axis[1], axis[0]])
            centre = np.array([rect.center_x, rect.center_y])
            for side in (-1.0, 1.0):
                along_jaw.append(centre + side * ALONG_JAW_PX * across)
                beyond.append(centre + side * BEYOND_FINGERS * rect.opening_px * axis)
        return fraction_on_mask(mask, along_jaw), fraction_on_mask(mask, beyond)

    on_jaw, past_fingers = probes(1.0)
    unflipped_on_jaw, unflipped_past_fingers = probes(-1.0)
    assert on_jaw > 0.75
    assert past_fingers < 0.2
    assert on_jaw > unflipped_on_jaw + 0.15
    assert past_fingers < unflipped_past_fingers


def test_real_views_have_1024_square_images_and_the_object_hash_as_object() -> None:
    dataset = JacquardDataset(real_object().parent)
    assert dataset.sample_ids == tuple(f"{view}_{REAL_HASH}" for view in range(3))
    assert dataset.object_ids == (REAL_HASH,) * 3
    sample = dataset.load(1)
    assert sample.rgb.shape == (*JACQUARD_SHAPE_HW, 3)
    with Image.open(real_object() / f"1_{REAL_HASH}_RGB.png") as image:
        assert np.array_equal(sample.rgb, np.asarray(image.convert("RGB")))
    assert np.isfinite(sample.depth_m).all()
    assert 1.0 < float(np.median(sample.depth_m)) < 2.0


def test_real_stereo_depth_is_nan_exactly_where_the_file_has_minus_one() -> None:
    dataset = JacquardDataset(real_object().parent, depth="stereo")
    for index, sample_id in enumerate(dataset.sample_ids):
        with Image.open(real_object() / f"{sample_id}_stereo_depth.tiff") as image:
            raw = np.asarray(image, dtype=np.float32)
        depth = dataset.load(index).depth_m
        invalid = raw == STEREO_INVALID
        assert invalid.any()
        assert np.array_equal(np.isnan(depth), invalid)
        assert not (depth == STEREO_INVALID).any()
        assert np.array_equal(depth[~invalid], raw[~invalid])


# --- the camera -------------------------------------------------------------------------------------


def test_views_of_jacquards_size_carry_its_camera_and_others_none(tmp_path: Path) -> None:
    write_view(tmp_path / "abc", 0, "abc", ["1;2;0;3;1"])
    assert JacquardDataset(tmp_path).load(0).intrinsics is None
    camera = CameraIntrinsics(5.0, 5.0, 2.5, 2.5, 6, 6)
    assert JacquardDataset(tmp_path, camera=camera).load(0).intrinsics == camera
    assert JacquardDataset(tmp_path, camera=None).load(0).intrinsics is None


def test_real_views_carry_jacquards_camera_and_a_camera_depth() -> None:
    dataset = JacquardDataset(real_object().parent)
    for index in range(len(dataset)):
        sample = dataset.load(index)
        assert sample.intrinsics == JACQUARD_INTRINSICS
        assert sample.camera_distance_m is None
        # The perfect depth is the camera's z: each row of the (tilted) table has one depth.
        rows = sample.depth_m[::256]
        assert np.allclose(rows[:, :64], rows[:, :1], atol=1e-6)


def test_the_focal_length_follows_from_the_labels_two_centimetre_jaws() -> None:
    """Jacquard's first line of a repeated grasp has its default 2 cm jaws; the others repeat it with other
    sizes. 1 cm of jaw at the grasp's depth spans fx * 0.01 / depth pixels."""
    estimates = []
    for view in range(3):
        depth = read_depth_tiff(real_object() / f"{view}_{REAL_HASH}_perfect_depth.tiff")
        groups: dict[tuple[float, ...], list[float]] = {}
        for line in grasp_file(view).read_text().splitlines():
            *grasp, jaw_px = (float(field) for field in line.split(";"))
            groups.setdefault(tuple(grasp), []).append(jaw_px)
        for (x, y, _, _), jaws_px in groups.items():
            base_px = jaws_px[0] / 2  # 1 cm
            assert np.allclose(np.array(jaws_px) / base_px, np.round(np.array(jaws_px) / base_px), atol=0.02)
            near = depth[round(y) - 5 : round(y) + 6, round(x) - 5 : round(x) + 6]
            estimates.append(base_px * float(np.nanmedian(near)) / 0.01)
    assert len(estimates) > 100
    assert np.median(estimates) == pytest.approx(JACQUARD_INTRINSICS.fx, rel=0.02)
