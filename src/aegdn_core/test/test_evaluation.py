"""Top-1 evaluation by the rectangle metric, and the picture grid of predictions."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import Tensor, nn

from aegdn_core.camera import CameraIntrinsics
from aegdn_core.datasets import GraspSample
from aegdn_core.errors import AegdnError, DatasetError, InputError
from aegdn_core.evaluation import (
    TRUTH_RGB,
    EvaluationResult,
    ImageEvaluation,
    evaluate,
    evaluate_predictor,
    save_prediction_grid,
    threshold_key,
)
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.model import ModelConfig, build_model
from aegdn_core.pipeline import DetectorConfig, GraspDetector
from aegdn_core.postprocess import PostprocessConfig
from aegdn_core.training.data import GraspTrainingData, open_dataset

NETWORK_PX = 48
REAL_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real"
IMAGE_PX = 96  # a 96 px image in a 48 px network: network pixel n sits at image pixel 2n + 0.5
PEAK_XY = (20, 24)
TRUTH = GraspRectangle(center_x=40.5, center_y=48.5, angle_rad=0.3, opening_px=40.0, jaw_px=20.0)
PLAIN = DetectorConfig(symmetry="none")


class _MapModel(nn.Module):
    """Stands in for a network: a quality peak at a chosen network pixel, one angle and width everywhere."""

    def __init__(self, angle_rad: float, opening_network_px: float) -> None:
        super().__init__()
        ys, xs = np.mgrid[0:NETWORK_PX, 0:NETWORK_PX]
        peak = np.exp(-((xs - PEAK_XY[0]) ** 2 + (ys - PEAK_XY[1]) ** 2) / (2 * 3.0**2))
        self.register_buffer("quality", torch.tensor(peak, dtype=torch.float32)[None, None])
        self.angle_rad = angle_rad
        self.width = opening_network_px / 150.0

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        quality = self.quality.expand(x.shape[0], -1, -1, -1)
        ones = torch.ones_like(quality)
        return quality, ones * math.cos(2 * self.angle_rad), ones * math.sin(2 * self.angle_rad), ones * self.width


class _Samples:
    """An in-memory dataset of plain scenes, each labelled with the given rectangles."""

    def __init__(
        self,
        labels: list[tuple[GraspRectangle, ...]],
        camera: CameraIntrinsics | None = None,
        camera_distance_m: float | None = None,
    ) -> None:
        self._labels = labels
        self._camera = camera
        self._camera_distance_m = camera_distance_m

    def __len__(self) -> int:
        return len(self._labels)

    @property
    def sample_ids(self) -> tuple[str, ...]:
        return tuple(f"s{i}" for i in range(len(self._labels)))

    @property
    def object_ids(self) -> tuple[str, ...]:
        return tuple(f"o{i}" for i in range(len(self._labels)))

    def load(self, index: int) -> GraspSample:
        rgb = np.full((IMAGE_PX, IMAGE_PX, 3), 90, np.uint8)
        depth = np.full((IMAGE_PX, IMAGE_PX), 0.7, np.float32)
        return GraspSample(
            rgb,
            depth,
            self._labels[index],
            self.object_ids[index],
            self.sample_ids[index],
            self._camera,
            self._camera_distance_m,
        )


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Small models run far faster on one thread: two stall each other on a busy two-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _detector(angle_rad: float, input_metres_per_px: float | None = None) -> GraspDetector:
    model = _MapModel(angle_rad, TRUTH.opening_px / 2)
    # A stand-in network is no AE-GDN graph to fuse: run it as it is. It ignores its input, so turned
    # copies of the view would average its one peak with three misplaced ones: no symmetry averaging.
    model_config = ModelConfig(dense_layers=2, input_size=NETWORK_PX)
    return GraspDetector(model, model_config, PLAIN, backend="eager", input_metres_per_px=input_metres_per_px)  # type: ignore[arg-type]


def test_a_prediction_equal_to_the_truth_scores_one_at_every_threshold() -> None:
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(TRUTH,), (TRUTH,)]))
    assert result.images == 2
    assert result.thresholds == (0.25, 0.30, 0.35)
    assert result.accuracy == (1.0, 1.0, 1.0)
    assert result.correct == (2, 2, 2)
    predicted = result.records[0].prediction.rectangle
    assert predicted.center_x == pytest.approx(TRUTH.center_x, abs=1e-6)
    assert predicted.center_y == pytest.approx(TRUTH.center_y, abs=1e-6)
    assert predicted.opening_px == pytest.approx(TRUTH.opening_px, rel=1e-5)
    assert result.records[0].best_iou == pytest.approx(1.0, abs=1e-5)


def test_a_prediction_turned_by_ninety_degrees_scores_zero() -> None:
    result = evaluate(_detector(TRUTH.angle_rad + math.pi / 2), _Samples([(TRUTH,)]))
    assert result.accuracy == (0.0, 0.0, 0.0)
    assert result.records[0].best_iou == 0.0


def test_accuracy_counts_each_image_by_any_of_its_truths() -> None:
    turned = GraspRectangle(TRUTH.center_x, TRUTH.center_y, TRUTH.angle_rad + math.pi / 2, 40.0, 20.0)
    far = GraspRectangle(5.0, 5.0, TRUTH.angle_rad, 40.0, 20.0)
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(turned,), (turned, TRUTH), (far,)]), batch_size=2)
    assert [record.correct[0] for record in result.records] == [False, True, False]
    assert result.accuracy_at(0.25) == pytest.approx(1 / 3)
    assert [record.truth_count for record in result.records] == [1, 2, 1]


def test_the_iou_threshold_decides_a_partly_overlapping_prediction() -> None:
    # Truth twice as long as the prediction: IoU 0.5 with rectangles of equal jaw, correct up to 0.35.
    longer = GraspRectangle(TRUTH.center_x, TRUTH.center_y, TRUTH.angle_rad, 80.0, 20.0)
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(longer,)]))
    assert result.records[0].best_iou == pytest.approx(0.5, abs=1e-4)
    assert result.correct == (1, 1, 1)
    shifted = GraspRectangle(TRUTH.center_x + 26.0, TRUTH.center_y, 0.0, 40.0, 20.0)
    result = evaluate(_detector(0.0), _Samples([(shifted,)]))
    # overlap 14 of 40 px along the axis: IoU 14 / 66 = 0.21, wrong at every threshold
    assert result.records[0].best_iou == pytest.approx(14 / 66, abs=1e-3)
    assert result.correct == (0, 0, 0)


def test_indices_select_the_evaluated_images_and_records_name_them() -> None:
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(TRUTH,)] * 4), indices=[3, 1])
    assert [(r.index, r.sample_id, r.object_id) for r in result.records] == [(3, "s3", "o3"), (1, "s1", "o1")]


def test_the_detector_config_sets_the_crop() -> None:
    # A 48 px crop at offset (0, 0) of the 96 px image maps network pixel n to image pixel n + x0 = n + 24.
    config = DetectorConfig(crop_size_px=48, symmetry="none")
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(TRUTH,)]), detector_config=config)
    assert result.records[0].prediction.rectangle.center_x == pytest.approx(24 + PEAK_XY[0], abs=1e-6)


CAMERA = CameraIntrinsics(fx=100.0, fy=100.0, cx=47.5, cy=47.5, width=IMAGE_PX, height=IMAGE_PX)


def test_a_metric_detector_crops_each_sample_by_its_camera() -> None:
    # 48 input pixels of 7 mm at 0.7 m (the scenes' depth) with fx 100 px: a 48 px square, from pixel 24.
    detector = _detector(TRUTH.angle_rad, input_metres_per_px=0.007)
    centred = evaluate(detector, _Samples([(TRUTH,)], CAMERA)).records[0].prediction.rectangle
    assert centred.center_x == pytest.approx(24 + PEAK_XY[0], abs=1e-6)
    # The sample says the scene is twice as far as its depth map does: a 24 px square from pixel 36.
    farther = evaluate(detector, _Samples([(TRUTH,)], CAMERA, camera_distance_m=1.4)).records[0].prediction
    assert farther.rectangle.center_x == pytest.approx(36 + (PEAK_XY[0] + 0.5) / 2 - 0.5, abs=1e-6)
    crop = DetectorConfig(input_scale="crop", symmetry="none")
    as_trained = evaluate(detector, _Samples([(TRUTH,)], CAMERA), detector_config=crop)
    assert as_trained.records[0].prediction.rectangle.center_x == pytest.approx(TRUTH.center_x, abs=1e-6)


def test_a_metric_detector_refuses_a_sample_without_a_camera_by_name() -> None:
    with pytest.raises(InputError, match="sample 's0': the metric input scale needs the camera's intrinsics"):
        evaluate(_detector(TRUTH.angle_rad, input_metres_per_px=0.007), _Samples([(TRUTH,)]))


def test_the_opening_ratio_is_the_prediction_over_the_nearest_truth() -> None:
    wide = GraspRectangle(TRUTH.center_x + 2.0, TRUTH.center_y, TRUTH.angle_rad, 80.0, 20.0)
    far_narrow = GraspRectangle(5.0, 5.0, TRUTH.angle_rad, 10.0, 5.0)
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(wide, far_narrow), (TRUTH,), (TRUTH,)]))
    assert [r.opening_ratio for r in result.records] == pytest.approx([0.5, 1.0, 1.0], rel=1e-5)
    assert result.median_opening_ratio == pytest.approx(1.0, rel=1e-5)


def test_a_bare_network_is_evaluated_in_eval_mode_and_left_in_its_mode() -> None:
    model = build_model(ModelConfig(dense_layers=2, input_size=NETWORK_PX))
    model.train()
    seen: list[bool] = []
    model.register_forward_pre_hook(lambda module, inputs: seen.append(module.training))
    result = evaluate(model, _Samples([(TRUTH,)] * 3), batch_size=2)
    assert result.images == 3
    assert seen == [False, False]
    assert model.training


def test_summary_is_json_ready_with_fractions_per_threshold() -> None:
    summary = evaluate(_detector(TRUTH.angle_rad), _Samples([(TRUTH,)])).summary()
    assert summary == {
        "images": 1,
        "without_grasp": 0,
        "accuracy": {"0.25": 1.0, "0.30": 1.0, "0.35": 1.0},
        "correct": {"0.25": 1, "0.30": 1, "0.35": 1},
        "median_opening_ratio": pytest.approx(1.0, rel=1e-5),
    }
    assert threshold_key(0.3) == "0.30"


def test_accuracy_at_an_unevaluated_threshold_is_refused() -> None:
    result = evaluate(_detector(TRUTH.angle_rad), _Samples([(TRUTH,)]))
    with pytest.raises(InputError, match=r"threshold 0\.5 was not evaluated"):
        result.accuracy_at(0.5)


def test_a_result_needs_records() -> None:
    with pytest.raises(DatasetError, match="at least one image"):
        EvaluationResult.from_records([], (0.25,))


def test_evaluate_needs_indices() -> None:
    with pytest.raises(DatasetError, match="at least one sample index"):
        evaluate(_detector(0.0), _Samples([(TRUTH,)]), indices=[])


def test_any_predictor_is_scored_by_the_same_rule_on_the_chosen_images() -> None:
    shifted = GraspRectangle(TRUTH.center_x + 30, TRUTH.center_y, TRUTH.angle_rad, TRUTH.opening_px, TRUTH.jaw_px)
    samples = _Samples([(TRUTH,), (shifted,), (TRUTH,)])
    seen: list[str] = []

    def predict(sample: GraspSample) -> DetectedGrasp:
        seen.append(sample.sample_id)
        return DetectedGrasp(TRUTH, 1.0)

    result = evaluate_predictor(predict, samples, indices=[1, 2])
    assert seen == ["s1", "s2"]
    assert [record.correct for record in result.records] == [(False, False, False), (True, True, True)]
    assert result.accuracy == pytest.approx((0.5, 0.5, 0.5))
    assert result.records[1].best_iou == pytest.approx(1.0)
    with pytest.raises(DatasetError, match="at least one sample index"):
        evaluate_predictor(predict, samples, indices=[])


def test_evaluate_needs_a_positive_batch_size() -> None:
    with pytest.raises(InputError, match="batch_size must be at least 1"):
        evaluate(_detector(0.0), _Samples([(TRUTH,)]), batch_size=0)


def test_a_bare_module_without_its_config_is_refused() -> None:
    with pytest.raises(InputError, match="must carry its ModelConfig"):
        evaluate(_MapModel(0.0, 10.0), _Samples([(TRUTH,)]))


def _records() -> list[ImageEvaluation]:
    return list(evaluate(_detector(0.0), _Samples([(TRUTH,)] * 3)).records)


def test_prediction_grid_tiles_images_and_draws_truths_in_their_colour(tmp_path: Path) -> None:
    dataset = _Samples([(TRUTH,)] * 3)
    samples = [dataset.load(i) for i in range(3)]
    records = _records()
    path = save_prediction_grid(
        tmp_path / "grid.png", samples, [r.prediction for r in records], [s.rectangles for s in samples], tile_px=64
    )
    grid = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert grid.shape == (128, 128, 3)  # 3 images: 2 columns, 2 rows
    top_left = grid[:64, :64].reshape(-1, 3)
    assert np.any(np.all(top_left == TRUTH_RGB, axis=1))
    assert not grid[64:, 64:].any()  # the fourth cell stays empty


def test_prediction_grid_takes_at_most_n_images_and_plain_rectangles(tmp_path: Path) -> None:
    samples = [_Samples([(TRUTH,)]).load(0)] * 5
    path = save_prediction_grid(tmp_path / "grid.png", samples, [TRUTH] * 5, [()] * 5, n=4, tile_px=32)
    assert cv2.imread(str(path)).shape == (64, 64, 3)


def test_prediction_grid_needs_matching_lengths(tmp_path: Path) -> None:
    sample = _Samples([(TRUTH,)]).load(0)
    with pytest.raises(InputError, match="differ in length"):
        save_prediction_grid(tmp_path / "g.png", [sample], [], [()])


def test_prediction_grid_needs_an_image(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="needs at least one image"):
        save_prediction_grid(tmp_path / "g.png", [], [], [])


def test_prediction_grid_needs_a_positive_tile(tmp_path: Path) -> None:
    sample = _Samples([(TRUTH,)]).load(0)
    with pytest.raises(InputError, match="tile_px must be positive"):
        save_prediction_grid(tmp_path / "g.png", [sample], [TRUTH], [()], tile_px=0)


@pytest.mark.parametrize("name", ["missing/grid.png", "grid.unknown"])
def test_prediction_grid_reports_a_file_it_cannot_write(tmp_path: Path, name: str) -> None:
    sample = _Samples([(TRUTH,)]).load(0)
    with pytest.raises(AegdnError, match="cannot write prediction grid"):
        save_prediction_grid(tmp_path / name, [sample], [DetectedGrasp(TRUTH, 0.9)], [()])


class _Oracle(nn.Module):
    """Answers each input with the training targets of the same image: a network that learnt perfectly."""

    def __init__(self, data: GraspTrainingData) -> None:
        super().__init__()
        self.data = data
        self.seen = 0

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        items = [self.data[self.seen + k] for k in range(x.shape[0])]
        self.seen += x.shape[0]
        # Training and evaluation must feed the network the same input for the same image.
        assert all(torch.equal(item.inputs, x[k]) for k, item in enumerate(items))
        targets = torch.stack([item.targets for item in items])
        return tuple(targets[:, j : j + 1] for j in range(4))


@pytest.mark.skipif(not REAL_DATA.is_dir(), reason="real Cornell and Jacquard samples are not available")
@pytest.mark.parametrize("kind", ["cornell", "jacquard"])
def test_training_targets_read_as_predictions_are_correct_on_real_samples(kind: str) -> None:
    dataset = open_dataset(kind, REAL_DATA / kind)  # type: ignore[arg-type]
    data = GraspTrainingData(dataset, list(range(len(dataset))), "rgbd", 300)
    # SPEC's 2 px blur: the default 8 px one is tuned for a network's maps and may merge two
    # neighbouring target rectangles of these large real objects into one peak between them.
    # The oracle answers the image, not a turned copy of it: no symmetry averaging.
    spec_blur = DetectorConfig(symmetry="none", postprocess=PostprocessConfig(quality_sigma_px=2.0))
    detector = GraspDetector(_Oracle(data), ModelConfig(), spec_blur, backend="eager")
    result = evaluate(detector, dataset, batch_size=2)
    assert result.images == len(dataset)
    assert result.accuracy == (1.0, 1.0, 1.0)
