"""Test-time symmetry averaging: the copies, their inverses, and the angle bookkeeping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aegdn_core.datasets import GraspSample
from aegdn_core.errors import InputError
from aegdn_core.evaluation import evaluate
from aegdn_core.grasp import GraspRectangle, rectangle_corners, rectangle_from_corners
from aegdn_core.model import ModelConfig, build_model
from aegdn_core.pipeline import DetectorConfig, GraspDetector
from aegdn_core.postprocess import best_grasp
from aegdn_core.preprocess import prepare_input
from aegdn_core.symmetry import Symmetry, symmetric_forward, symmetries
from aegdn_core.targets import make_targets

SIZE = 64


def _moved_rectangle(rect: GraspRectangle, g: Symmetry) -> GraspRectangle:
    """The rectangle as it lies in the image after ``g``: its corners moved pixel-centre to pixel-centre."""
    x, y = rectangle_corners(rect).T
    if g.transpose:
        x, y = y, x
    if g.flip_rows:
        y = SIZE - 1 - y
    if g.flip_columns:
        x = SIZE - 1 - x
    return rectangle_from_corners(np.stack([x, y], axis=1))


def _merged(targets_per_copy: list, group: tuple[Symmetry, ...]) -> list[np.ndarray]:
    """Merge given per-copy maps as if a network had returned them for the copies of ``group``."""
    outputs = tuple(
        torch.from_numpy(np.stack([getattr(t, name) for t in targets_per_copy]))[:, None]
        for name in ("quality", "cos2", "sin2", "width")
    )
    batch = torch.zeros(1, 4, SIZE, SIZE)
    return [m[0, 0].numpy() for m in symmetric_forward(lambda _copies: outputs, batch, group)]


@pytest.mark.parametrize(("which", "count"), [("none", 1), ("rotations", 4), ("dihedral", 8)])
def test_sets_hold_distinct_symmetries_that_undo(which: str, count: int) -> None:
    group = symmetries(which)
    image = torch.arange(SIZE * SIZE, dtype=torch.float32).reshape(1, SIZE, SIZE)
    moved = [g.apply(image) for g in group]
    assert len(group) == count
    assert len({tuple(m.flatten().tolist()) for m in moved}) == count
    for g, m in zip(group, moved, strict=True):
        assert torch.equal(g.undo(m), image)


def test_rotations_are_the_quarter_turns() -> None:
    image = torch.arange(SIZE * SIZE, dtype=torch.float32).reshape(SIZE, SIZE)
    turned = {tuple(g.apply(image).flatten().tolist()) for g in symmetries("rotations")}
    expected = {tuple(torch.rot90(image, k).flatten().tolist()) for k in range(4)}
    assert turned == expected


def test_unknown_set_is_refused() -> None:
    with pytest.raises(InputError, match="symmetry set"):
        symmetries("octagonal")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="symmetry set"):
        DetectorConfig(symmetry="mirrors")  # type: ignore[arg-type]


@pytest.mark.parametrize("angle_deg", [0.0, 20.0, 45.0, -60.0, 89.0])
def test_moved_labels_merge_back_to_the_labels(angle_deg: float) -> None:
    """The targets of each moved rectangle, moved back with the angle corrected, are the rectangle's own targets.

    This ties the sign rules to the angle convention of the targets (and so of the training labels).
    """
    rect = GraspRectangle(center_x=30.0, center_y=25.0, angle_rad=math.radians(angle_deg), opening_px=30.0, jaw_px=12.0)
    group = symmetries("dihedral")
    reference = make_targets([rect], SIZE, SIZE)
    per_copy = [make_targets([_moved_rectangle(rect, g)], SIZE, SIZE) for g in group]
    for g, copy_targets in zip(group, per_copy, strict=True):
        merged = _merged([copy_targets], (g,))
        # Rasterising a moved polygon can differ on a few edge pixels; the angle where both are labelled must match.
        inside = (reference.quality > 0) & (merged[0] > 0)
        assert np.mean(merged[0] == reference.quality) > 0.98
        np.testing.assert_allclose(merged[1][inside], reference.cos2[inside], atol=1e-5)
        np.testing.assert_allclose(merged[2][inside], reference.sin2[inside], atol=1e-5)
    merged = _merged(per_copy, group)
    centre = (25, 30)
    assert merged[0][centre] == pytest.approx(1.0)
    assert math.atan2(merged[2][centre], merged[1][centre]) / 2 == pytest.approx(rect.angle_rad, abs=1e-5)


def test_disagreeing_copies_shorten_the_angle_vector_instead_of_dragging_it() -> None:
    group = symmetries("rotations")
    # Two copies say 0°, two say 90°, each in its own frame, after correction: the vector cancels.
    zeros = torch.zeros(4, 1, 8, 8)
    cos2 = torch.tensor([g.cos2_sign * s for g, s in zip(group, (1.0, 1.0, -1.0, -1.0), strict=True)])
    outputs = (zeros, cos2[:, None, None, None].expand(4, 1, 8, 8), zeros, zeros)
    _, merged_cos, merged_sin, _ = symmetric_forward(lambda _copies: outputs, torch.zeros(1, 4, 8, 8), group)
    assert torch.allclose(merged_cos, torch.zeros(()))
    assert torch.allclose(merged_sin, torch.zeros(()))


def test_inputs_must_be_square_batches() -> None:
    with pytest.raises(InputError, match="square"):
        symmetric_forward(lambda batch: (batch,) * 4, torch.zeros(1, 4, 32, 48), symmetries("rotations"))
    with pytest.raises(InputError, match="square"):
        symmetric_forward(lambda batch: (batch,) * 4, torch.zeros(4, 48, 48), symmetries("none"))


@pytest.fixture(scope="module")
def seeded_detectors() -> dict[str, GraspDetector]:
    torch.manual_seed(3)
    config = ModelConfig(input_size=48)
    model = build_model(config).eval()
    plain = GraspDetector(model, config, DetectorConfig(symmetry="none"))
    return {
        which: plain.with_config(DetectorConfig(symmetry=which)) for which in ("none", "rotations", "dihedral")
    }


def test_no_symmetry_is_the_plain_forward_pass(seeded_detectors: dict[str, GraspDetector]) -> None:
    network_input = np.random.default_rng(0).random((4, 48, 48), dtype=np.float32)
    merged = seeded_detectors["none"].predict_maps(network_input)
    with torch.inference_mode():
        direct = seeded_detectors["none"].backend(torch.from_numpy(network_input)[None])
    for mine, theirs in zip(merged, direct, strict=True):
        np.testing.assert_array_equal(mine, theirs[0, 0].numpy())


@pytest.mark.parametrize("which", ["rotations", "dihedral"])
def test_averaged_network_turns_with_its_input(seeded_detectors: dict[str, GraspDetector], which: str) -> None:
    """Averaged over a set, the maps of a turned input are the turned maps: exactly what the averaging is for."""
    detector = seeded_detectors[which]
    network_input = np.random.default_rng(1).random((4, 48, 48), dtype=np.float32)
    quarter_turn = symmetries("rotations")[1]
    turned_input = quarter_turn.apply(torch.from_numpy(network_input)).contiguous().numpy()
    maps = detector.predict_maps(network_input)
    turned_maps = detector.predict_maps(turned_input)
    signs = (1.0, quarter_turn.cos2_sign, quarter_turn.sin2_sign, 1.0)
    for sign, mine, turned in zip(signs, maps, turned_maps, strict=True):
        expected = sign * quarter_turn.apply(torch.from_numpy(mine)).numpy()
        np.testing.assert_allclose(turned, expected, atol=2e-4)
    # The plain network is not equivariant, so the property above is the averaging's doing.
    plain = seeded_detectors["none"]
    plain_turned = quarter_turn.apply(torch.from_numpy(plain.predict_maps(network_input)[0])).numpy()
    assert not np.allclose(plain.predict_maps(turned_input)[0], plain_turned, atol=2e-4)



class _NoisyScenes:
    """Two scenes of random colour and depth: inputs on which a seeded network's maps vary."""

    def __len__(self) -> int:
        return 2

    @property
    def sample_ids(self) -> tuple[str, ...]:
        return ("a", "b")

    @property
    def object_ids(self) -> tuple[str, ...]:
        return ("a", "b")

    def load(self, index: int) -> GraspSample:
        rng = np.random.default_rng(index)
        rgb = rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)
        depth = rng.uniform(0.5, 0.7, (48, 48)).astype(np.float32)
        truth = GraspRectangle(center_x=24.0, center_y=24.0, angle_rad=0.0, opening_px=20.0, jaw_px=10.0)
        return GraspSample(rgb, depth, (truth,), self.object_ids[index], self.sample_ids[index])


@pytest.mark.parametrize("which", ["none", "rotations"])
def test_evaluation_scores_the_grasp_the_detector_finds(seeded_detectors: dict[str, GraspDetector], which: str) -> None:
    """``evaluate`` batches its own forward passes; with a symmetry set they must average as the detector's do."""
    detector = seeded_detectors[which]
    scenes = _NoisyScenes()
    result = evaluate(detector, scenes, batch_size=2)
    for record in result.records:
        sample = scenes.load(record.index)
        crop = detector.config.crop_for(48, 48, 48)
        maps = detector.predict_maps(prepare_input(sample.rgb, sample.depth_m, crop, "rgbd"))
        expected = best_grasp(*maps, config=detector.config.postprocess, crop=crop).rectangle
        got = record.prediction.rectangle
        assert (got.center_x, got.center_y) == (expected.center_x, expected.center_y)
        assert got.angle_rad == pytest.approx(expected.angle_rad, abs=1e-3)
    other = "rotations" if which == "none" else "none"
    assert any(
        r.prediction.rectangle != o.prediction.rectangle
        for r, o in zip(result.records, evaluate(seeded_detectors[other], scenes).records, strict=True)
    )
