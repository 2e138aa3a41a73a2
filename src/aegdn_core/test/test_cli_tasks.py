"""``aegdn train``, ``aegdn evaluate`` and ``aegdn predict`` from the command line to their output."""

from __future__ import annotations

import argparse
import json
import math
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from aegdn_core import cli_tasks
from aegdn_core.checkpoint import save_checkpoint, update_checkpoint_metadata
from aegdn_core.datasets import GraspSample
from aegdn_core.grasp import GraspRectangle
from aegdn_core.model import ModelConfig, build_model
from aegdn_core.pipeline import INPUT_SCALE_METADATA_KEY, DetectorConfig, GraspDetector
from aegdn_core.symmetry import DEFAULT_SYMMETRY
from aegdn_core.training.data import write_dataset_card, write_jacquard_view

NETWORK_PX = 24
REAL_SAMPLES = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real"
TABLETOP = REAL_SAMPLES / "tabletop" / "blue_mug.npy"


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models run far faster on one thread: two stall each other on a busy two-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="aegdn")
    cli_tasks.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.handler(args))


def _scene(object_id: str, index: int) -> GraspSample:
    rgb = np.full((48, 64, 3), 100, np.uint8)
    depth = np.full((48, 64), 0.6, np.float32)
    x0 = 14 + 6 * index
    rgb[18:30, x0 : x0 + 16] = (220, 40, 40)
    depth[18:30, x0 : x0 + 16] = 0.56
    grasp = GraspRectangle(x0 + 8.0, 24.0, 0.0, 20.0, 8.0)
    return GraspSample(rgb, depth, (grasp,), object_id, object_id)


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic")
    splits = {"box": "train", "can": "train", "cup": "test"}
    for index, object_id in enumerate(splits):
        for view in range(2):
            write_jacquard_view(root, _scene(object_id, index + view), view)
    write_dataset_card(root, {object_id: {"split": split} for object_id, split in splits.items()})
    return root


def _weights(path: Path, modality: str = "rgbd", quality: float | None = None) -> Path:
    config = ModelConfig(modality=modality, dense_layers=1, input_size=NETWORK_PX)  # type: ignore[arg-type]
    model = build_model(config)
    if quality is not None:
        # Constant maps: every pixel a grasp of this quality, angle 0 and an opening of 0.1 x 150 px.
        with torch.no_grad():
            for head, bias in (
                (model.quality_head, quality),
                (model.cos_head, 1.0),
                (model.sin_head, 0.0),
                (model.width_head, 0.1),
            ):
                head.weight.zero_()
                head.bias.fill_(bias)
    save_checkpoint(path, model, config, {"note": "test"})
    return path


def test_evaluate_json_prints_one_object_with_images_and_accuracy_fractions(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _weights(tmp_path / "w.safetensors")
    argv = ["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--weights", str(weights)]
    assert _run([*argv, "--split", "object", "--json", "--device", "cpu"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["images"] == 2  # the card's test object, two views
    assert set(report["accuracy"]) == {"0.25", "0.30", "0.35"}
    assert all(0.0 <= value <= 1.0 for value in report["accuracy"].values())
    assert report["split"] == "object"
    assert "baseline" not in report
    assert _run([*argv, "--split", "object", "--json", "--device", "cpu", "--baseline"]) == 0
    with_baseline = json.loads(capsys.readouterr().out)
    assert with_baseline["accuracy"] == report["accuracy"]
    assert with_baseline["baseline"]["images"] == 2
    assert set(with_baseline["baseline"]["accuracy"]) == {"0.25", "0.30", "0.35"}


@pytest.mark.parametrize(("flag", "expected"), [([], DEFAULT_SYMMETRY), (["--symmetry", "none"], "none")])
def test_evaluate_averages_over_the_chosen_symmetry_and_says_so(
    synthetic_root: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    flag: list[str],
    expected: str,
) -> None:
    used: list[str] = []
    real_evaluate = cli_tasks.evaluate

    def spying_evaluate(detector: GraspDetector, *args: object, **kwargs: object) -> object:
        used.append(detector.config.symmetry)
        return real_evaluate(detector, *args, **kwargs)

    monkeypatch.setattr(cli_tasks, "evaluate", spying_evaluate)
    weights = _weights(tmp_path / "w.safetensors")
    argv = ["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--weights", str(weights), "--json"]
    assert _run([*argv, *flag]) == 0
    assert json.loads(capsys.readouterr().out)["symmetry"] == expected
    assert used == [expected]


def test_evaluate_all_scores_every_sample_and_writes_a_grid(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _weights(tmp_path / "w.safetensors")
    grid = tmp_path / "grid.png"
    argv = ["evaluate", "--dataset", "jacquard", "--root", str(synthetic_root), "--weights", str(weights)]
    assert _run([*argv, "--all", "--json", "--grid", str(grid), "--grid-images", "4"]) == 0
    assert json.loads(capsys.readouterr().out)["images"] == 6
    assert cv2.imread(str(grid)).shape[:2] == (512, 512)  # 4 tiles of 256 px, 2 x 2


def test_evaluate_prints_a_table_by_default(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _weights(tmp_path / "w.safetensors")
    argv = ["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--weights", str(weights)]
    assert _run([*argv, "--test-fraction", "0.34"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "images  2"
    assert [line.split()[0] for line in lines[2:]] == ["0.25", "0.30", "0.35"]
    assert _run([*argv, "--test-fraction", "0.34", "--baseline"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[5].startswith("depth-only blob baseline")
    assert [line.split()[0] for line in lines[8:]] == ["0.25", "0.30", "0.35"]


def test_evaluate_without_weights_uses_the_shipped_ones(
    synthetic_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped = _weights(tmp_path / "shipped.safetensors")
    monkeypatch.setattr(cli_tasks, "default_weights_path", lambda: shipped)
    assert _run(["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["weights"] == str(shipped)


def test_evaluate_reports_missing_weights_on_stderr(
    synthetic_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli_tasks, "default_weights_path", lambda: tmp_path / "absent.safetensors")
    status = _run(["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root)])
    assert status == cli_tasks.EXIT_UNUSABLE_WEIGHTS
    assert "absent.safetensors does not exist" in capsys.readouterr().err


def test_train_runs_and_reports_its_checkpoints(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["train", "--dataset", "synthetic", "--root", str(synthetic_root), "--out", str(out)]
    settings = ["--input-size", str(NETWORK_PX), "--dense-layers", "1", "--batch-size", "2", "--epochs", "3"]
    flags = ["--split", "object", "--max-steps", "2", "--no-hourglass", "--no-attention", "--no-progress"]
    assert _run([*argv, *settings, *flags, "--device", "cpu", "--modality", "depth"]) == 0
    output = capsys.readouterr().out
    assert "stopped after epoch 1, step 2 (max_steps)" in output
    assert (out / "last.safetensors").is_file()
    config = json.loads((out / "train_config.json").read_text())
    assert (config["attention"], config["hourglass"], config["modality"]) == (False, False, "depth")
    assert config["init_weights"] == ""
    # A fine-tune of those weights in another folder; weights of another architecture are refused.
    tuned = tmp_path / "tuned"
    start = str(out / "last.safetensors")
    fine_tune = [*settings, *flags, "--device", "cpu", "--modality", "depth", "--init-weights", start]
    assert _run([*argv[:-1], str(tuned), *fine_tune]) == 0
    assert json.loads((tuned / "train_config.json").read_text())["init_weights"] == start
    status = _run([*argv[:-1], str(tmp_path / "other"), *fine_tune, "--dense-layers", "2"])
    assert status == cli_tasks.EXIT_UNUSABLE_WEIGHTS
    assert "cannot start from" in capsys.readouterr().err


def test_train_reports_an_invalid_setting_with_status_two(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--dataset", "synthetic", "--root", str(synthetic_root), "--out", str(tmp_path), "--epochs", "0"]
    assert _run(argv) == cli_tasks.EXIT_BAD_SETTING
    assert "aegdn train: epochs must be >= 1" in capsys.readouterr().err


def _tabletop(tmp_path: Path) -> tuple[Path, Path, np.ndarray, dict[str, float]]:
    if not TABLETOP.is_file():
        pytest.skip("the real tabletop frame is not available")
    with warnings.catch_warnings():
        # The frame was pickled by an old NumPy whose module names now warn when unpickled.
        warnings.simplefilter("ignore", DeprecationWarning)
        frame = np.load(TABLETOP, allow_pickle=True, encoding="latin1").item()
    rgb_path, depth_path = tmp_path / "rgb.png", tmp_path / "depth.npy"
    cv2.imwrite(str(rgb_path), cv2.cvtColor(frame["image"], cv2.COLOR_RGB2BGR))
    np.save(depth_path, frame["depth"].astype(np.float32))
    k = frame["intrinsics_matrix"]
    return rgb_path, depth_path, frame["depth"], {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}


def _intrinsic_args(intrinsics: dict[str, float]) -> list[str]:
    return [item for name, value in intrinsics.items() for item in (f"--{name}", str(value))]


def test_predict_json_on_the_real_tabletop_frame_gives_grasps_in_pixels_and_camera_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rgb, depth, depth_m, intrinsics = _tabletop(tmp_path)
    weights = _weights(tmp_path / "w.safetensors", quality=0.9)
    picture = tmp_path / "picture.png"
    argv = ["predict", "--rgb", str(rgb), "--depth", str(depth), "--weights", str(weights), "--out", str(picture)]
    assert _run([*argv, *_intrinsic_args(intrinsics), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert cv2.imread(str(picture)).shape == (480, 640, 3)
    assert report["crop"] == {"x0": 80, "y0": 0, "size_px": 480, "output_size": NETWORK_PX}
    grasps = report["grasps"]
    assert grasps
    for grasp in grasps:
        assert set(grasp) == {"rank", "quality", "pixel", "depth_m", "camera", "rejection"}
        assert grasp["quality"] == pytest.approx(0.9, abs=1e-5)
        assert grasp["pixel"]["opening_px"] == pytest.approx(15.0 * 480 / NETWORK_PX, rel=1e-4)
    located = [g for g in grasps if g["camera"] is not None]
    assert located
    for grasp in located:
        x_m, _, z_m = grasp["camera"]["position_m"]
        assert z_m == pytest.approx(grasp["depth_m"])
        assert x_m == pytest.approx((grasp["pixel"]["x"] - intrinsics["cx"]) * z_m / intrinsics["fx"])
        assert 0.3 < z_m < 1.0  # the real frame's table lies 0.36 to 0.9 m away
        assert float(np.nanmin(depth_m)) <= z_m <= float(np.nanmax(depth_m))


def test_predict_without_intrinsics_reports_pixels_only_and_prints_a_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rgb, depth, _, _ = _tabletop(tmp_path)
    weights = _weights(tmp_path / "w.safetensors", quality=0.9)
    argv = ["predict", "--rgb", str(rgb), "--depth", str(depth), "--weights", str(weights)]
    assert _run([*argv, "--out", str(tmp_path / "p.png"), "--json"]) == 0
    assert all(g["camera"] is None for g in json.loads(capsys.readouterr().out)["grasps"])
    assert _run([*argv, "--out", str(tmp_path / "p.png")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith(f"picture: {tmp_path / 'p.png'}")
    assert lines[1].startswith("#0  q 0.900")


def test_predict_runs_the_grasp_checks_on_the_real_tabletop_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fake weights' grasps include one on the bare table: the support check rejects it; every flag
    reaches the detector's checks."""
    rgb, depth, _, intrinsics = _tabletop(tmp_path)
    weights = _weights(tmp_path / "w.safetensors", quality=0.9)
    argv = ["predict", "--rgb", str(rgb), "--depth", str(depth), "--weights", str(weights)]
    argv += ["--out", str(tmp_path / "p.png"), *_intrinsic_args(intrinsics), "--json"]
    configs: list[DetectorConfig] = []
    from_checkpoint = GraspDetector.from_checkpoint

    def recording(path: Path, config: DetectorConfig, **kwargs: Any) -> GraspDetector:
        configs.append(config)
        return from_checkpoint(path, config, **kwargs)

    monkeypatch.setattr(GraspDetector, "from_checkpoint", recording)

    def grasps(*flags: str) -> list[dict[str, Any]]:
        assert _run([*argv, *flags]) == 0
        return json.loads(capsys.readouterr().out)["grasps"]

    unsupported = "nothing stands between the fingers"
    plain = grasps()
    supported = grasps("--require-support")
    assert not any(unsupported in g["rejection"] for g in plain)
    rejected = [g for g in supported if unsupported in g["rejection"]]
    assert rejected
    assert all(g["camera"] is None for g in rejected)
    grasps("--fit-opening", "--fit-max-turn", "30", "--fit-max-slide", "0.04", "--collision-check", "downweight")
    checks = [c.checks for c in configs]
    turns = [(c.fit_turn_max_deg, c.fit_slide_max_m) for c in checks]
    assert [(c.collision, c.require_support, c.fit_opening) for c in checks] == [
        ("off", False, False),
        ("off", True, False),
        ("downweight", False, True),
    ]
    assert turns == [(0.0, 0.0), (0.0, 0.0), (30.0, 0.04)]


def test_predict_refuses_grasp_checks_without_a_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _predict_error(tmp_path, capsys, ["--fit-opening"])
    assert status == cli_tasks.EXIT_BAD_SETTING
    assert "the grasp checks need the camera: give --fx --fy --cx --cy" in err


def _flat_frame(tmp_path: Path, depth_name: str = "depth.tiff") -> tuple[Path, Path]:
    rgb = np.full((48, 64, 3), 120, np.uint8)
    depth = np.full((48, 64), 0.5, np.float32)
    rgb_path, depth_path = tmp_path / "rgb.png", tmp_path / depth_name
    cv2.imwrite(str(rgb_path), rgb)
    if depth_path.suffix == ".npy":
        np.save(depth_path, depth)
    else:
        cv2.imwrite(str(depth_path), depth)
    return rgb_path, depth_path


def test_predict_reads_tiff_depth_and_locates_grasps_with_intrinsics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rgb, depth = _flat_frame(tmp_path)
    weights = _weights(tmp_path / "w.safetensors", quality=0.8)
    argv = [
        "predict",
        "--rgb",
        str(rgb),
        "--depth",
        str(depth),
        "--weights",
        str(weights),
        "--out",
        str(tmp_path / "p.png"),
    ]
    assert _run([*argv, "--fx", "60", "--fy", "60", "--cx", "32", "--cy", "24"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # the flat table is 0.5 m away: the third camera coordinate of each grasp is its depth
    assert lines[1].split("camera (")[1].split(")")[0].split(", ")[2] == "0.500"


def test_predict_draws_depth_only_frames_on_the_depth_picture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, depth = _flat_frame(tmp_path, "depth.npy")
    weights = _weights(tmp_path / "w.safetensors", modality="depth", quality=0.8)
    picture = tmp_path / "p.png"
    assert _run(["predict", "--depth", str(depth), "--weights", str(weights), "--out", str(picture), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["grasps"]) >= 1
    assert cv2.imread(str(picture)).shape == (48, 64, 3)


def _predict_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], depth: Path | None = None
) -> tuple[int, str]:
    rgb, flat_depth = _flat_frame(tmp_path)
    weights = _weights(tmp_path / "w.safetensors")
    argv = ["predict", "--rgb", str(rgb), "--depth", str(depth or flat_depth), "--weights", str(weights)]
    status = _run([*argv, "--out", str(tmp_path / "p.png"), *extra])
    return status, capsys.readouterr().err


def test_predict_needs_all_four_intrinsics_or_none(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, err = _predict_error(tmp_path, capsys, ["--fx", "600"])
    assert status == cli_tasks.EXIT_BAD_SETTING
    assert "give all four of --fx --fy --cx --cy, or none" in err


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("depth.png", None, "must be .npy \\(metres\\) or a float32 .tif/.tiff"),
        ("depth.npy", np.zeros((4, 4), np.uint16), "must be a 2-D float array in metres"),
        ("depth.npy", np.zeros((4, 4, 2), np.float32), "must be a 2-D float array in metres"),
        ("depth.npy", b"not an array", "cannot read depth"),
    ],
)
def test_predict_refuses_depth_it_cannot_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, content: Any, message: str
) -> None:
    path = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(path, content)
    else:
        path.write_bytes(content or b"")
    status, err = _predict_error(tmp_path, capsys, [], depth=path)
    assert status == cli_tasks.EXIT_FAILED
    assert re.search(message, err)


def test_predict_reports_a_picture_it_cannot_write(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rgb, depth = _flat_frame(tmp_path)
    weights = _weights(tmp_path / "w.safetensors")
    out = tmp_path / "absent" / "p.png"
    assert (
        _run(["predict", "--rgb", str(rgb), "--depth", str(depth), "--weights", str(weights), "--out", str(out)]) == 1
    )
    assert "cannot write picture" in capsys.readouterr().err


def test_every_subcommand_is_registered() -> None:
    parser = argparse.ArgumentParser(prog="aegdn")
    commands = parser.add_subparsers(dest="command")
    cli_tasks.register(commands)
    assert set(commands.choices) == {"train", "evaluate", "predict", "export"}
    assert math.isfinite(parser.parse_args(["train", "--dataset", "cornell", "--root", "x"]).lr)


def _metric_weights(path: Path, metres_per_px: float) -> Path:
    weights = _weights(path, quality=0.8)
    update_checkpoint_metadata(weights, {INPUT_SCALE_METADATA_KEY: str(metres_per_px)})
    return weights


def test_predict_crops_at_the_weights_scale_with_a_camera_and_by_pixels_without(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rgb, depth = _flat_frame(tmp_path)
    weights = _metric_weights(tmp_path / "w.safetensors", 0.01)
    argv = ["predict", "--rgb", str(rgb), "--depth", str(depth), "--weights", str(weights), "--json"]
    camera = ["--fx", "60", "--fy", "60", "--cx", "32", "--cy", "24"]
    sides = []
    for extra in (camera, [], [*camera, "--input-scale", "crop"]):
        assert _run([*argv, "--out", str(tmp_path / "p.png"), *extra]) == 0
        sides.append(json.loads(capsys.readouterr().out)["crop"]["size_px"])
    # 24 input pixels of 1 cm at 0.5 m with fx 60 px: 28.8 px; without a camera, or asked to, the largest square.
    assert sides == [29, 48, 48]


def test_evaluate_says_how_it_scaled_the_input_and_reports_the_opening_ratio(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _weights(tmp_path / "w.safetensors", quality=0.8)
    argv = ["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--all", "--json", "--device", "cpu"]
    assert _run([*argv, "--weights", str(weights)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["input_scale"] == "input scale crop: the largest centre square"
    # Every predicted opening is 0.1 x 150 network px = 30 image px (48 px crop at 24 px); the labels' are 20.
    assert report["median_opening_ratio"] == pytest.approx(1.5, rel=1e-4)
    # Weights that know their scale need each view's camera, and these views (no ledger) have none.
    metric = _metric_weights(tmp_path / "metric.safetensors", 0.01)
    assert _run([*argv, "--weights", str(metric)]) == cli_tasks.EXIT_FAILED
    assert "the metric input scale needs the camera's intrinsics" in capsys.readouterr().err


def test_evaluate_with_grasp_checks_refuses_views_without_a_camera(
    synthetic_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _weights(tmp_path / "w.safetensors", quality=0.8)
    argv = ["evaluate", "--dataset", "synthetic", "--root", str(synthetic_root), "--all", "--weights", str(weights)]
    assert _run([*argv, "--fit-opening"]) == cli_tasks.EXIT_FAILED
    assert "has no camera intrinsics: the grasp checks measure in metres" in capsys.readouterr().err


def test_evaluate_with_the_opening_fit_scores_real_cornell_openings_nearer_the_labels(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The shipped weights on the six real Cornell frames: their openings are a median 1.8 times the labels';
    the fit and its turn (the node's defaults) bring that to about 1.3, and the blob grasp is scored alike."""
    cornell = REAL_SAMPLES / "cornell"
    if not cornell.is_dir():
        pytest.skip("the real Cornell samples are not available")
    argv = ["evaluate", "--dataset", "cornell", "--root", str(cornell), "--all", "--json", "--device", "cpu"]
    assert _run(argv) == 0
    plain = json.loads(capsys.readouterr().out)
    assert _run([*argv, "--fit-opening", "--fit-max-turn", "45", "--baseline"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert plain["grasp_checks"] is None
    assert fitted["grasp_checks"]["fit_opening"] is True
    assert fitted["grasp_checks"]["fit_turn_max_deg"] == 45.0
    assert abs(math.log(fitted["median_opening_ratio"])) < abs(math.log(plain["median_opening_ratio"]))
    assert fitted["correct"]["0.35"] >= plain["correct"]["0.35"]
    assert fitted["baseline"]["images"] == 6
