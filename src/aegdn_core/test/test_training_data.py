"""Training data: crops, prepared inputs and targets that line up with the labels in network pixels."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.datasets import CornellDataset, GraspSample, JacquardDataset, rotate_zoom
from aegdn_core.datasets.jacquard import grades_path, write_grasp_grades
from aegdn_core.errors import DatasetError
from aegdn_core.grasp import GraspRectangle
from aegdn_core.pipeline import DetectorConfig
from aegdn_core.preprocess import CropResize, prepare_input
from aegdn_core.training import data as training_data
from aegdn_core.training.data import (
    DATASET_CARD_NAME,
    LEDGER_DIR_NAME,
    GraspTrainingData,
    SyntheticDataset,
    collate,
    open_dataset,
    split_indices,
    write_dataset_card,
    write_jacquard_view,
)

NETWORK_PX = 48
REAL_CORNELL = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real" / "cornell"


def _scene(object_id: str, width: int = 128, height: int = 96, shift_px: float = 0.0) -> GraspSample:
    """A grey table at 0.6 m with a red box at 0.55 m and one grasp across the box."""
    rgb = np.full((height, width, 3), 120, np.uint8)
    depth = np.full((height, width), 0.6, np.float32)
    x0, y0 = int(width / 2 - 10 + shift_px), int(height / 2 - 8)
    rgb[y0 : y0 + 16, x0 : x0 + 20] = (200, 30, 30)
    depth[y0 : y0 + 16, x0 : x0 + 20] = 0.55
    grasp = GraspRectangle(center_x=60.0 + shift_px, center_y=40.0, angle_rad=0.4, opening_px=30.0, jaw_px=12.0)
    return GraspSample(rgb=rgb, depth_m=depth, rectangles=(grasp,), object_id=object_id, sample_id=object_id)


def _write_synthetic(root: Path, splits: dict[str, str], views: int = 2) -> Path:
    for object_id in splits:
        for view in range(views):
            write_jacquard_view(root, _scene(object_id, shift_px=2.0 * view), view)
    write_dataset_card(
        root, {object_id: {"split": split} for object_id, split in splits.items()}, {"generator": "test"}
    )
    return root


def test_item_targets_have_quality_one_at_the_label_centre_in_network_pixels(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}, views=1))
    item = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX)[0]
    # 128x96 image: centred 96 px square from column 16, resized by 0.5 (pixel centres on integers)
    expected_x, expected_y = (60.0 - 16 + 0.5) * 0.5 - 0.5, (40.0 + 0.5) * 0.5 - 0.5
    assert item.rectangles.shape == (1, 5)
    np.testing.assert_allclose(item.rectangles[0].tolist(), [expected_x, expected_y, 0.4, 15.0, 6.0], atol=1e-4)
    quality, cos2, sin2, width = item.targets
    row, column = round(expected_y), round(expected_x)
    assert quality[row, column] == 1.0
    assert cos2[row, column] == pytest.approx(math.cos(0.8), abs=1e-6)
    assert sin2[row, column] == pytest.approx(math.sin(0.8), abs=1e-6)
    assert width[row, column] == pytest.approx(15.0 / 150.0, abs=1e-6)
    assert quality[0, 0] == 0.0


def test_without_augmentation_the_input_is_what_the_detector_would_feed_the_network(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}, views=1))
    sample = dataset.load(0)
    crop = DetectorConfig().crop_for(96, 128, NETWORK_PX)
    item = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX)[0]
    np.testing.assert_array_equal(item.inputs.numpy(), prepare_input(sample.rgb, sample.depth_m, crop, "rgbd"))


@pytest.mark.parametrize(("modality", "channels"), [("depth", 1), ("rgb", 3), ("rgbd", 4)])
def test_collate_stacks_inputs_and_targets_and_keeps_rectangle_sets_apart(
    tmp_path: Path, modality: str, channels: int
) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train", "cup": "test"}, views=1))
    data = GraspTrainingData(dataset, [0, 1], modality, NETWORK_PX, crop_size_px=80)
    batch = collate([data[0], data[1]])
    assert batch.inputs.shape == (2, channels, NETWORK_PX, NETWORK_PX)
    assert all(target.shape == (2, 1, NETWORK_PX, NETWORK_PX) for target in batch.targets)
    assert [r.shape for r in batch.rectangles] == [(1, 5), (1, 5)]
    assert batch.indices.tolist() == [0, 1]
    # an 80 px crop is scaled by 48 / 80 instead of 48 / 96
    assert batch.rectangles[0][0, 3].item() == pytest.approx(30.0 * NETWORK_PX / 80)


def test_augmented_targets_follow_the_transformed_labels(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}, views=1))
    data = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX, augment=True, seed=3)
    angles = set()
    for epoch in range(6):
        data.set_epoch(epoch)
        item = data[0]
        x, y, angle = item.rectangles[0, :3].tolist()
        angles.add(round(angle, 4))
        if 0 <= round(x) < NETWORK_PX and 0 <= round(y) < NETWORK_PX:
            assert item.targets[0, round(y), round(x)] == 1.0
    assert len(angles) > 1  # quarter turns change the label's angle between epochs


def test_augmentation_is_the_same_for_the_same_epoch_and_differs_between_epochs(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}, views=1))
    data = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX, augment=True, seed=1)
    data.set_epoch(4)
    first, again = data[0], data[0]
    data.set_epoch(5)
    other = data[0]
    assert torch.equal(first.inputs, again.inputs)
    assert not torch.equal(first.rectangles, other.rectangles)


@pytest.mark.skipif(not REAL_CORNELL.is_dir(), reason="real Cornell samples are not available")
def test_real_cornell_targets_are_one_at_every_label_centre_inside_the_crop() -> None:
    dataset = CornellDataset(REAL_CORNELL)
    data = GraspTrainingData(dataset, list(range(len(dataset))), "rgbd", 300)
    for position in range(len(data)):
        item = data[position]
        centres = item.rectangles[:, :2].round().long()
        inside = ((centres >= 0) & (centres < 300)).all(dim=1)
        values = item.targets[0, centres[inside, 1], centres[inside, 0]]
        assert inside.any()
        # Overlapping labels can paint over a centre only with another label's centre region.
        assert torch.all(values == 1.0)


def test_synthetic_dataset_exposes_the_card_split(tmp_path: Path) -> None:
    root = _write_synthetic(tmp_path, {"box": "train", "cup": "test", "mug": "train"})
    dataset = SyntheticDataset(root)
    assert len(dataset) == 6
    assert dataset.objects_in_split("test") == ("cup",)
    assert dataset.objects_in_split("train") == ("box", "mug")
    test = dataset.indices_in_split("test")
    assert [dataset.object_ids[i] for i in test] == ["cup", "cup"]
    split = split_indices(dataset, "object")
    assert split.test == test
    assert set(split.train) | set(split.test) == set(range(6))
    assert dataset.load(test[0]).object_id == "cup"
    assert dataset.sample_ids[0] == "0_box"


def test_image_split_of_a_synthetic_dataset_is_the_seeded_random_one(tmp_path: Path) -> None:
    dataset = SyntheticDataset(_write_synthetic(tmp_path, {"box": "train", "cup": "test"}, views=5))
    split = split_indices(dataset, "image", test_fraction=0.2, seed=7)
    assert split == split_indices(dataset, "image", test_fraction=0.2, seed=7)
    assert len(split.test) == 2


@pytest.mark.parametrize("kind", ["jacquard", "synthetic"])
def test_open_dataset_opens_the_named_layout(tmp_path: Path, kind: str) -> None:
    dataset = open_dataset(kind, _write_synthetic(tmp_path, {"box": "train", "cup": "test"}))  # type: ignore[arg-type]
    assert len(dataset) == 4
    assert isinstance(dataset, SyntheticDataset if kind == "synthetic" else JacquardDataset)


def test_open_dataset_opens_cornell(tmp_path: Path) -> None:
    folder = tmp_path / "01"
    folder.mkdir()
    sample = _scene("01")
    cv2.imwrite(str(folder / "pcd0100r.png"), sample.rgb)
    cv2.imwrite(str(folder / "pcd0100d.tiff"), sample.depth_m)
    (folder / "pcd0100cpos.txt").write_text("10 10\n40 10\n40 20\n10 20\n")
    assert isinstance(open_dataset("cornell", tmp_path), CornellDataset)


def test_open_dataset_rejects_an_unknown_kind(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="dataset kind must be one of"):
        open_dataset("graspnet", tmp_path)  # type: ignore[arg-type]


def test_split_indices_rejects_an_unknown_kind(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}))
    with pytest.raises(ValueError, match="split kind must be one of"):
        split_indices(dataset, "scene")  # type: ignore[arg-type]


def test_objects_in_split_rejects_an_unknown_side(tmp_path: Path) -> None:
    dataset = SyntheticDataset(_write_synthetic(tmp_path, {"box": "train", "cup": "test"}))
    with pytest.raises(ValueError, match="split must be one of"):
        dataset.objects_in_split("validation")


def test_synthetic_dataset_needs_its_card(tmp_path: Path) -> None:
    _write_synthetic(tmp_path, {"box": "train"})
    (tmp_path / DATASET_CARD_NAME).unlink()
    with pytest.raises(DatasetError, match=r"has no dataset_card\.json"):
        SyntheticDataset(tmp_path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"{not json", "cannot read dataset card"),
        (b"\xff\xfe\x00", "cannot read dataset card"),
        (b"[1, 2]", "with an 'objects' mapping"),
        (json.dumps({"objects": {"box": {"split": "val"}}}).encode(), "has split 'val'"),
        (json.dumps({"objects": {"box": "train"}}).encode(), "has split None"),
    ],
)
def test_a_malformed_card_is_refused(tmp_path: Path, content: bytes, message: str) -> None:
    _write_synthetic(tmp_path, {"box": "train"})
    (tmp_path / DATASET_CARD_NAME).write_bytes(content)
    with pytest.raises(DatasetError, match=message):
        SyntheticDataset(tmp_path)


def test_a_card_must_list_every_object_with_views(tmp_path: Path) -> None:
    _write_synthetic(tmp_path, {"box": "train", "cup": "test"})
    write_dataset_card(tmp_path, {"box": {"split": "train"}})
    with pytest.raises(DatasetError, match=r"does not list objects \['cup'\]"):
        SyntheticDataset(tmp_path)


def test_card_objects_without_views_are_allowed(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _write_synthetic(tmp_path, {"box": "train"})
    write_dataset_card(tmp_path, {"box": {"split": "train"}, "ghost": {"split": "test"}})
    caplog.set_level("INFO")
    dataset = SyntheticDataset(tmp_path)
    assert dataset.objects_in_split("test") == ("ghost",)
    assert dataset.indices_in_split("test") == ()
    assert "1 objects that have no views" in caplog.text


def test_written_views_read_back_through_the_jacquard_reader(tmp_path: Path) -> None:
    sample = _scene("box")
    depth = sample.depth_m.copy()
    depth[0, 0] = np.nan
    holed = GraspSample(sample.rgb, depth, sample.rectangles, "box", "anything")
    grasp_file = write_jacquard_view(tmp_path, holed, 3)
    assert grasp_file == tmp_path / "box" / "3_box_grasps.txt"
    loaded = JacquardDataset(tmp_path).load(0)
    np.testing.assert_array_equal(loaded.rgb, sample.rgb)
    assert np.isnan(loaded.depth_m[0, 0])
    np.testing.assert_array_equal(loaded.depth_m[1:], sample.depth_m[1:])
    assert loaded.rectangles[0].angle_rad == pytest.approx(0.4, abs=1e-6)


@pytest.mark.parametrize("object_id", ["", "..", "a/b"])
def test_write_jacquard_view_rejects_ids_that_are_not_folder_names(tmp_path: Path, object_id: str) -> None:
    sample = _scene("box")
    bad = GraspSample(sample.rgb, sample.depth_m, sample.rectangles, object_id, "x")
    with pytest.raises(DatasetError, match="cannot be used as a folder name"):
        write_jacquard_view(tmp_path, bad, 0)


def test_write_jacquard_view_rejects_a_negative_view(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="view number must be non-negative"):
        write_jacquard_view(tmp_path, _scene("box"), -1)


def test_write_jacquard_view_reports_a_folder_it_cannot_make(tmp_path: Path) -> None:
    (tmp_path / "box").write_text("a file where the folder should be")
    with pytest.raises(DatasetError, match="cannot write Jacquard view"):
        write_jacquard_view(tmp_path, _scene("box"), 0)


def test_write_jacquard_view_reports_images_opencv_did_not_write(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(training_data.cv2, "imwrite", lambda *args, **kwargs: False)
    with pytest.raises(DatasetError, match="OpenCV could not write"):
        write_jacquard_view(tmp_path, _scene("box"), 0)


def test_write_dataset_card_rejects_an_object_without_a_split(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="needs a split"):
        write_dataset_card(tmp_path, {"box": {"name": "box"}})


@pytest.mark.parametrize("problem", ["missing folder", "unserialisable"])
def test_write_dataset_card_reports_a_card_it_cannot_write(tmp_path: Path, problem: str) -> None:
    root = tmp_path / "absent" if problem == "missing folder" else tmp_path
    extra = {"when": object()} if problem == "unserialisable" else None
    with pytest.raises(DatasetError, match="cannot write dataset card"):
        write_dataset_card(root, {"box": {"split": "train"}}, extra)


def test_training_data_needs_indices(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}))
    with pytest.raises(DatasetError, match="at least one sample index"):
        GraspTrainingData(dataset, [], "rgbd", NETWORK_PX)


def test_training_data_rejects_indices_outside_the_dataset(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}))
    with pytest.raises(DatasetError, match=r"sample indices \[2\] lie outside"):
        GraspTrainingData(dataset, [0, 2], "rgbd", NETWORK_PX)


def test_training_data_rejects_a_negative_seed(tmp_path: Path) -> None:
    dataset = JacquardDataset(_write_synthetic(tmp_path, {"box": "train"}))
    with pytest.raises(DatasetError, match="seed must be non-negative"):
        GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX, seed=-1)


def test_collate_rejects_an_empty_batch() -> None:
    with pytest.raises(DatasetError, match="cannot collate an empty batch"):
        collate([])


# --- cameras and the input scale -------------------------------------------------------------------

SCENE_K = [[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]]


def _write_ledger(root: Path, view: str, entry: object) -> None:
    ledger = root / LEDGER_DIR_NAME
    ledger.mkdir(exist_ok=True)
    (ledger / f"{view}.json").write_text(json.dumps(entry))


def test_synthetic_samples_carry_their_views_camera_from_the_ledger(tmp_path: Path) -> None:
    root = _write_synthetic(tmp_path, {"box": "train"})
    _write_ledger(root, "0", {"index": 0, "K": SCENE_K})
    dataset = SyntheticDataset(root)
    assert dataset.load(0).intrinsics == CameraIntrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    assert dataset.load(1).intrinsics is None  # view 1 has no ledger entry


@pytest.mark.parametrize("entry", [{"index": 0}, {"K": [1.0, 2.0]}, {"K": [[0.0, 0, 1], [0, 0, 1], [0, 0, 1]]}])
def test_a_ledger_entry_without_a_usable_camera_is_refused(tmp_path: Path, entry: object) -> None:
    root = _write_synthetic(tmp_path, {"box": "train"})
    _write_ledger(root, "0", entry)
    with pytest.raises(DatasetError, match="no usable camera matrix 'K'"):
        SyntheticDataset(root).load(0)


def test_the_training_scale_is_the_crop_over_the_input_times_distance_over_fx(tmp_path: Path) -> None:
    root = _write_synthetic(tmp_path, {"box": "train"})
    camera = CameraIntrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    dataset = JacquardDataset(root, camera=camera)
    # The largest square, 96 px, fed at 48: 2 px of 0.6 m / 100 px each per input pixel (the table's depth).
    assert GraspTrainingData(dataset, [0, 1], "rgbd", NETWORK_PX).metres_per_input_px() == pytest.approx(0.012)
    sized = GraspTrainingData(dataset, [0, 1], "rgbd", NETWORK_PX, crop_size_px=80)
    assert sized.metres_per_input_px(max_samples=1) == pytest.approx(80 / 48 * 0.6 / 100)
    assert GraspTrainingData(JacquardDataset(root, camera=None), [0], "rgbd", NETWORK_PX).metres_per_input_px() is None


def test_the_cut_square_keeps_its_camera_and_augmentation_drops_it() -> None:
    camera = CameraIntrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    sample = GraspSample(
        np.zeros((96, 128, 3), np.uint8), np.full((96, 128), 0.6, np.float32), (), "box", "0", camera
    )
    square = training_data._cut_square(sample, CropResize(16, 0, 96, NETWORK_PX))
    assert square.intrinsics == CameraIntrinsics(100.0, 100.0, 47.5, 47.5, 96, 96)
    assert rotate_zoom(square, math.pi / 2, 0.8).intrinsics is None


def test_a_graded_label_sets_its_quality_target_to_its_grade_through_augmentation_unless_grades_are_off(
    tmp_path: Path,
) -> None:
    root = _write_synthetic(tmp_path, {"box": "train"}, views=1)
    write_grasp_grades(grades_path(next(root.rglob("*_grasps.txt"))), [0.75])
    dataset = JacquardDataset(root)
    assert dataset.load(0).grades == (0.75,)
    for augment in (False, True):
        graded = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX, augment=augment, seed=5)[0]
        assert graded.targets[0].max().item() == pytest.approx(0.75)
        # The angle and width targets still mark the label where its quality is the grade.
        assert (graded.targets[3][graded.targets[0] > 0] > 0).all()
    binary = GraspTrainingData(dataset, [0], "rgbd", NETWORK_PX, graded_labels=False)[0]
    assert binary.targets[0].max().item() == 1.0
