"""GraspDetector: from an aligned frame to ranked grasps in the camera and base frames."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from aegdn_core.camera import CameraIntrinsics, deproject_pixel
from aegdn_core.errors import InputError
from aegdn_core.model import ModelConfig, build_model
from aegdn_core.pipeline import DetectorConfig, GraspDetector
from aegdn_core.postprocess import PostprocessConfig

INPUT_SIZE = 300
INTRINSICS = CameraIntrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)


class _PeakModel(nn.Module):
    """Stands in for a trained network: one quality peak at a chosen network pixel, fixed angle and width."""

    def __init__(self, peak_xy: tuple[int, int], angle_rad: float, width_px: float) -> None:
        super().__init__()
        ys, xs = np.mgrid[0:INPUT_SIZE, 0:INPUT_SIZE]
        quality = np.exp(-((xs - peak_xy[0]) ** 2 + (ys - peak_xy[1]) ** 2) / (2 * 6.0**2))
        self.register_buffer("quality", torch.tensor(quality, dtype=torch.float32)[None, None])
        self.angle_rad = angle_rad
        self.width = width_px / 150.0

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        ones = torch.ones_like(self.quality).expand(x.shape[0], -1, -1, -1)
        return (
            self.quality.expand(x.shape[0], -1, -1, -1),
            ones * math.cos(2 * self.angle_rad),
            ones * math.sin(2 * self.angle_rad),
            ones * self.width,
        )


def _detector(model: nn.Module, config: DetectorConfig | None = None) -> GraspDetector:
    # A stand-in network is no AE-GDN graph to fuse: run it as it is. It ignores its input, so it
    # is run without symmetry averaging (which would add three turned copies of its one peak).
    config = dataclasses.replace(config or DetectorConfig(), symmetry="none")
    return GraspDetector(model, ModelConfig(modality="rgbd", input_size=INPUT_SIZE), config, backend="eager")  # type: ignore[arg-type]


def _frame(depth_value_m: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.full((480, 640, 3), 120, np.uint8)
    depth = np.full((480, 640), depth_value_m, np.float32)
    return rgb, depth


def test_the_peak_is_reported_in_original_pixels_after_undoing_the_crop() -> None:
    detector = _detector(_PeakModel((150, 75), angle_rad=0.3, width_px=60.0))
    rgb, depth = _frame()
    detection = detector.detect(rgb, depth, INTRINSICS)
    best = detection.candidates[0].image.rectangle
    # default crop: the centred 480 px square, resized 480 → 300 (scale 1.6)
    assert best.center_x == pytest.approx(80 + (150 + 0.5) * 1.6 - 0.5, abs=1e-3)
    assert best.center_y == pytest.approx((75 + 0.5) * 1.6 - 0.5, abs=1e-3)
    assert best.opening_px == pytest.approx(60.0 * 1.6, rel=1e-3)
    assert best.angle_rad == pytest.approx(0.3, abs=1e-4)


def test_the_pose_is_the_deprojection_of_the_reported_pixel_and_its_base_frame_image() -> None:
    detector = _detector(_PeakModel((100, 200), angle_rad=-0.5, width_px=45.0))
    rgb, depth = _frame(0.55)
    T_base_camera = np.eye(4)
    T_base_camera[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_base_camera[:3, 3] = [0.4, 0.1, 0.9]
    candidate = detector.detect(rgb, depth, INTRINSICS, T_base_camera, base_frame="world").valid[0]
    rect = candidate.image.rectangle
    expected_camera = deproject_pixel(INTRINSICS, rect.center_x, rect.center_y, 0.55)
    assert candidate.in_camera is not None
    assert candidate.in_base is not None
    np.testing.assert_allclose(candidate.in_camera.position_m, expected_camera, atol=1e-9)
    np.testing.assert_allclose(candidate.in_base.position_m, T_base_camera[:3, :3] @ expected_camera + [0.4, 0.1, 0.9])
    assert candidate.in_base.frame == "world"
    assert candidate.in_camera.opening_m == pytest.approx(rect.opening_px * 0.55 / 600.0)


def test_a_grasp_on_invalid_depth_is_kept_with_its_reason_but_has_no_pose() -> None:
    detector = _detector(_PeakModel((150, 150), angle_rad=0.0, width_px=40.0))
    rgb, depth = _frame()
    depth[200:280, 280:360] = np.nan  # a hole under the peak (image pixel ≈ (320, 240))
    detection = detector.detect(rgb, depth, INTRINSICS)
    assert detection.candidates[0].in_camera is None
    assert "no valid depth" in detection.candidates[0].rejection
    assert detection.valid == ()


def test_a_region_of_interest_confines_the_grasps() -> None:
    config = DetectorConfig(roi_xywh=(400, 200, 200, 200))
    detector = _detector(_PeakModel((20, 280), angle_rad=0.0, width_px=30.0), config)
    rgb, depth = _frame()
    rect = detector.detect(rgb, depth, INTRINSICS).candidates[0].image.rectangle
    assert 400 <= rect.center_x < 600
    assert 200 <= rect.center_y < 400


def test_a_random_network_runs_end_to_end_and_ranks_its_grasps() -> None:
    torch.manual_seed(0)
    config = DetectorConfig(postprocess=PostprocessConfig(quality_threshold=-1e9, max_grasps=4))
    detector = GraspDetector(build_model(ModelConfig()), ModelConfig(), config)
    rgb, depth = _frame()
    detection = detector.detect(rgb, depth, INTRINSICS)
    qualities = [c.image.quality for c in detection.candidates]
    assert len(qualities) == 4
    assert qualities == sorted(qualities, reverse=True)
    assert detection.quality_map.shape == (INPUT_SIZE, INPUT_SIZE)


def test_a_depth_image_without_any_valid_pixel_is_refused() -> None:
    detector = _detector(_PeakModel((150, 150), 0.0, 40.0))
    rgb, depth = _frame()
    with pytest.raises(InputError, match="no valid pixel"):
        detector.detect(rgb, np.zeros_like(depth), INTRINSICS)


def test_camera_info_for_another_image_size_is_refused() -> None:
    detector = _detector(_PeakModel((150, 150), 0.0, 40.0))
    rgb, depth = _frame()
    small = CameraIntrinsics(fx=300.0, fy=300.0, cx=160.0, cy=120.0, width=320, height=240)
    with pytest.raises(InputError, match="camera info is for 320x240"):
        detector.detect(rgb, depth, small)


def test_a_depth_image_that_is_not_two_dimensional_is_refused() -> None:
    detector = _detector(_PeakModel((150, 150), 0.0, 40.0))
    rgb, depth = _frame()
    with pytest.raises(InputError, match=r"must be \[H, W\]"):
        detector.detect(rgb, depth[..., None], INTRINSICS)


def test_a_region_of_interest_outside_the_image_is_refused() -> None:
    with pytest.raises(InputError, match="does not fit"):
        DetectorConfig(roi_xywh=(600, 400, 200, 200)).crop_for(480, 640, INPUT_SIZE)


def test_negative_crop_and_depth_window_settings_are_refused() -> None:
    with pytest.raises(InputError, match="crop_size_px"):
        DetectorConfig(crop_size_px=-1)
    with pytest.raises(InputError, match="depth_radius_px"):
        DetectorConfig(depth_radius_px=-1)


def test_weights_bring_the_crop_they_were_trained_on_unless_one_is_given(tmp_path) -> None:
    from aegdn_core.checkpoint import save_checkpoint
    from aegdn_core.pipeline import CROP_METADATA_KEY

    config = ModelConfig(dense_layers=2, input_size=48)
    weights = tmp_path / "small.safetensors"
    save_checkpoint(weights, build_model(config), config, {CROP_METADATA_KEY: "336"})
    assert GraspDetector.from_checkpoint(weights).config.crop_size_px == 336
    assert GraspDetector.from_checkpoint(weights, DetectorConfig(crop_size_px=400)).config.crop_size_px == 400
    untagged = tmp_path / "untagged.safetensors"
    save_checkpoint(untagged, build_model(config), config)
    assert GraspDetector.from_checkpoint(untagged).config.crop_size_px == 0


def test_the_fused_default_backend_finds_the_same_grasps_as_eager() -> None:
    torch.manual_seed(1)
    config = DetectorConfig(postprocess=PostprocessConfig(quality_threshold=-1e9, max_grasps=3))
    model_config = ModelConfig(dense_layers=4, input_size=96)
    model = build_model(model_config)
    rgb, depth = _frame()
    eager = GraspDetector(model, model_config, config, backend="eager").detect(rgb, depth, INTRINSICS)
    fused = GraspDetector(model, model_config, config).detect(rgb, depth, INTRINSICS)
    assert fused.candidates[0].image.rectangle.center_x == eager.candidates[0].image.rectangle.center_x
    assert fused.candidates[0].image.rectangle.center_y == eager.candidates[0].image.rectangle.center_y
    np.testing.assert_allclose(fused.quality_map, eager.quality_map, atol=1e-4)


def test_new_settings_keep_the_network_and_its_backend() -> None:
    detector = _detector(_PeakModel((150, 150), 0.0, 40.0))
    changed = detector.with_config(DetectorConfig(crop_size_px=200))
    assert changed.config.crop_size_px == 200
    assert detector.config.crop_size_px == 0
    assert changed.backend is detector.backend
    assert changed.model is detector.model


def test_warming_up_runs_the_network_once_on_an_input_of_its_own_shape() -> None:
    seen: list[tuple[int, ...]] = []
    model = _PeakModel((150, 150), 0.0, 40.0)
    model.register_forward_pre_hook(lambda _module, args: seen.append(tuple(args[0].shape)))
    _detector(model).warm_up()
    assert seen == [(1, 4, INPUT_SIZE, INPUT_SIZE)]
