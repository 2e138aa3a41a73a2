"""The quality threshold that tells a grasp from an empty table, chosen on validation views and kept with the weights.

A network that always reports its best peak makes a robot close on air once the table is clear. The
threshold is therefore calibrated, not guessed: the shipped weights' best quality is measured on rendered
views of an empty table and of single training objects (``ros2 run grasp_sim_bridge calibrate_threshold``),
and the threshold is the lowest value, on a 0.01 grid, that no more than ``allowed_empty_views`` of the empty
views reach. The result, with the peaks it was chosen from, is ``weights/quality_threshold.json``; the
detector's ``quality_threshold`` and the loop's ``--min-quality`` default to it. Other weights need their own
calibration: their qualities live on their own scale.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

from aegdn_core.errors import InputError

__all__ = [
    "SHIPPED_THRESHOLD_FILE",
    "ThresholdCalibration",
    "calibrate_quality_threshold",
    "read_calibration",
    "shipped_quality_threshold",
]

SHIPPED_THRESHOLD_FILE = Path(__file__).resolve().parent / "weights" / "quality_threshold.json"
THRESHOLD_STEP = 0.01
"""Thresholds are rounded up to this grid, so the value reads cleanly in a parameter file."""
NO_PEAK = -1.0
"""The best quality recorded for a view in which the network found no peak at all."""


@dataclass(frozen=True)
class ThresholdCalibration:
    """A calibrated threshold and the evidence for it: each view's best quality, empty and with an object."""

    threshold: float
    weights: str
    allowed_empty_views: int
    empty_peaks: tuple[float, ...]
    object_peaks: tuple[float, ...]
    seed: int

    @property
    def empty_views_with_grasp(self) -> int:
        """Empty-table views whose best grasp would still be reported (quality above the threshold)."""
        return sum(peak > self.threshold for peak in self.empty_peaks)

    @property
    def object_views_with_grasp(self) -> int:
        """Views of one object in which a grasp is still reported."""
        return sum(peak > self.threshold for peak in self.object_peaks)

    def as_json(self) -> dict[str, object]:
        record = asdict(self)
        record["empty_views_with_grasp"] = self.empty_views_with_grasp
        record["object_views_with_grasp"] = self.object_views_with_grasp
        return record

    @classmethod
    def from_json(cls, record: dict[str, object]) -> ThresholdCalibration:
        try:
            calibration = cls(
                threshold=float(record["threshold"]),  # type: ignore[arg-type]
                weights=str(record["weights"]),
                allowed_empty_views=int(record["allowed_empty_views"]),  # type: ignore[call-overload]
                empty_peaks=tuple(float(v) for v in record["empty_peaks"]),  # type: ignore[attr-defined]
                object_peaks=tuple(float(v) for v in record["object_peaks"]),  # type: ignore[attr-defined]
                seed=int(record["seed"]),  # type: ignore[call-overload]
            )
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"not a threshold calibration record: {err!r}") from err
        if not math.isfinite(calibration.threshold):
            raise InputError(f"a calibrated threshold must be finite, got {calibration.threshold}")
        return calibration


def calibrate_quality_threshold(
    empty_peaks: Sequence[float],
    object_peaks: Sequence[float],
    *,
    allowed_empty_views: int = 0,
    weights: str = "",
    seed: int = 0,
) -> ThresholdCalibration:
    """The lowest threshold on the 0.01 grid that at most ``allowed_empty_views`` of the empty views' best
    qualities exceed (a grasp is reported when its quality is above the threshold, as in post-processing).

    ``object_peaks`` do not move the threshold; they show what it costs (views of an object left without a
    grasp). With ``allowed_empty_views`` 0 and n empty views, a new empty view tops the highest of them with a
    chance of about 1 in n + 1.
    """
    if not empty_peaks:
        raise InputError("calibration needs at least one empty-table view")
    if not 0 <= allowed_empty_views < len(empty_peaks):
        raise InputError(
            f"allowed_empty_views must be in [0, {len(empty_peaks) - 1}] for {len(empty_peaks)} views, "
            f"got {allowed_empty_views}"
        )
    peaks = [*empty_peaks, *object_peaks]
    if not all(math.isfinite(peak) for peak in peaks):
        raise InputError("every view's best quality must be finite (a view without a peak counts as -1)")
    highest_kept_out = sorted(empty_peaks, reverse=True)[allowed_empty_views]
    # Rounded to 9 places first so that float noise (0.15 / 0.01 = 15.000000000000002) does not add a step;
    # a peak exactly on the grid is kept out too, since only qualities above the threshold are reported.
    threshold = max(0.0, math.ceil(round(highest_kept_out / THRESHOLD_STEP, 9)) * THRESHOLD_STEP)
    if threshold < highest_kept_out:  # the rounding took a hair off the peak (e.g. 1e-12 rounds to 0)
        threshold += THRESHOLD_STEP
    return ThresholdCalibration(
        threshold=round(threshold, 6),
        weights=weights,
        allowed_empty_views=allowed_empty_views,
        empty_peaks=tuple(float(p) for p in empty_peaks),
        object_peaks=tuple(float(p) for p in object_peaks),
        seed=seed,
    )


def read_calibration(path: Path) -> ThresholdCalibration:
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the threshold calibration {path}: {err}") from err
    if not isinstance(record, dict):
        raise InputError(f"{path}: a threshold calibration is a JSON object")
    return ThresholdCalibration.from_json(record)


@cache
def shipped_quality_threshold() -> float:
    """The shipped weights' calibrated threshold: the default of the detector and of the loop's ``--min-quality``."""
    return read_calibration(SHIPPED_THRESHOLD_FILE).threshold
