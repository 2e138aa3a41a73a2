"""Grasp-trial records and their report: the per-object table and the success rate; pure Python.

What counts (the convention of the pybullet grasping studies, SPEC §8):
- an **attempt** is one pick the executor ran, or one observation in which it found nothing it could
  execute while an object was still on the table (a trial that could not run at all counts as one
  failed attempt too, with its error);
- **single**: each trial is one scene with one object and exactly one attempt;
- **clutter**: each trial is one scene with several objects, picked one at a time while the simulator
  still has an object on the table (:mod:`grasp_sim_bridge.pick_rounds`): every pick is an attempt, and
  a cleared table ends the trial; a grasp still reported there is counted apart, as a false grasp on an
  empty table, never as an attempt;
- **success rate** = held picks / attempts; in clutter also the **clearance rate** = objects removed /
  objects placed.
A pick is attributed to the object it lifted, else to the object nearest the fingertips when they
closed (the simulator's ground truth), else to the scene's only object, else to ``UNKNOWN_OBJECT``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

__all__ = [
    "SCENES",
    "UNKNOWN_OBJECT",
    "ObjectRow",
    "PickRecord",
    "Scene",
    "TrialRecord",
    "TrialSummary",
    "counted_attempts",
    "format_failures",
    "format_report",
    "summarize",
    "summary_json",
]

Scene = Literal["single", "clutter"]
SCENES: tuple[str, ...] = ("single", "clutter")
UNKNOWN_OBJECT = "(unknown)"
_PERCENT = 100.0


@dataclass(frozen=True)
class PickRecord:
    """One pick attempt as the executor reported it.

    ``object_name`` is the object it lifted, ``target_name`` the one nearest the fingertips at
    closing (either may be empty); ``detected`` whether the observation had any grasp.
    """

    executed: bool
    success: bool
    detected: bool
    stage: str
    message: str
    object_name: str = ""
    target_name: str = ""
    duration_s: float = 0.0


@dataclass(frozen=True)
class TrialRecord:
    """One scene: its seed and objects, the picks made in it, and an error when it could not run."""

    index: int
    seed: int
    scene: Scene
    objects: tuple[str, ...]
    picks: tuple[PickRecord, ...]
    duration_s: float
    error: str = ""
    false_empty_grasp: bool = False
    cleared: bool = False


@dataclass(frozen=True)
class ObjectRow:
    """Attempts and held picks attributed to one object."""

    name: str
    attempts: int
    successes: int

    @property
    def success_rate(self) -> float:
        """Held picks / attempts; 0 without attempts."""
        return self.successes / self.attempts if self.attempts else 0.0


@dataclass(frozen=True)
class TrialSummary:
    """Totals over all trials and the per-object rows, sorted by name."""

    scene: str
    trials: int
    attempts: int
    successes: int
    detections: int
    picks_attempted: int
    objects_placed: int
    objects_cleared: int
    errors: int
    mean_trial_s: float
    rows: tuple[ObjectRow, ...]
    cleared_tables: int = 0
    false_empty_grasps: int = 0

    @property
    def success_rate(self) -> float:
        """Held picks / attempts; 0 without attempts."""
        return self.successes / self.attempts if self.attempts else 0.0

    @property
    def clearance_rate(self) -> float:
        """Objects removed / objects placed; 0 without objects."""
        return self.objects_cleared / self.objects_placed if self.objects_placed else 0.0


def _attributed(trial: TrialRecord, pick: PickRecord) -> str:
    if pick.object_name:
        return pick.object_name
    if pick.target_name:
        return pick.target_name
    if len(trial.objects) == 1:
        return trial.objects[0]
    return UNKNOWN_OBJECT


def counted_attempts(trial: TrialRecord) -> list[PickRecord]:
    """The picks of ``trial`` that count as attempts (see the module docstring), in order."""
    if trial.scene == "single":
        if trial.picks:
            return [trial.picks[0]]
        reason = trial.error or "the executor reported no attempt"
        return [PickRecord(executed=False, success=False, detected=False, stage="trial", message=reason)]
    counted = list(trial.picks)
    if not counted and trial.error:
        counted.append(PickRecord(executed=False, success=False, detected=False, stage="trial", message=trial.error))
    return counted


def summarize(trials: Sequence[TrialRecord], scene: str) -> TrialSummary:
    """Count attempts, held picks, detections and clearance over ``trials``; one row per object."""
    per_object: dict[str, list[int]] = {}
    attempts = successes = detections = executed = placed = cleared = errors = 0
    for trial in trials:
        errors += bool(trial.error)
        placed += len(trial.objects)
        cleared += sum(pick.success for pick in trial.picks if pick.executed)
        detections += sum(pick.detected for pick in trial.picks)
        executed += sum(pick.executed for pick in trial.picks)
        for pick in counted_attempts(trial):
            counts = per_object.setdefault(_attributed(trial, pick), [0, 0])
            counts[0] += 1
            counts[1] += int(pick.success)
            attempts += 1
            successes += int(pick.success)
    rows = tuple(ObjectRow(name, counts[0], counts[1]) for name, counts in sorted(per_object.items()))
    mean_s = sum(trial.duration_s for trial in trials) / len(trials) if trials else 0.0
    return TrialSummary(
        scene=scene,
        trials=len(trials),
        attempts=attempts,
        successes=successes,
        detections=detections,
        picks_attempted=executed,
        objects_placed=placed,
        objects_cleared=cleared,
        errors=errors,
        mean_trial_s=mean_s,
        rows=rows,
        cleared_tables=sum(trial.cleared for trial in trials),
        false_empty_grasps=sum(trial.false_empty_grasp for trial in trials),
    )


def format_report(summary: TrialSummary) -> str:
    """The per-object table (attempts, held, rate) and the totals, as lines of text."""
    width = max([len("object"), len("all"), *(len(row.name) for row in summary.rows)])
    header = f"{'object':<{width}}  attempts  held    rate"
    lines = [header, "-" * len(header)]
    for row in summary.rows:
        lines.append(f"{row.name:<{width}}  {row.attempts:8d}  {row.successes:4d}  {row.success_rate * _PERCENT:5.1f}%")
    lines.append("-" * len(header))
    lines.append(
        f"{'all':<{width}}  {summary.attempts:8d}  {summary.successes:4d}  {summary.success_rate * _PERCENT:5.1f}%"
    )
    lines.append(
        f"success rate {summary.success_rate * _PERCENT:.1f}% ({summary.successes}/{summary.attempts}) over "
        f"{summary.trials} {summary.scene} trial(s); grasps detected in {summary.detections} observation(s), "
        f"{summary.picks_attempted} pick(s) executed, {summary.errors} trial error(s), "
        f"{summary.mean_trial_s:.1f} s per trial"
    )
    if summary.scene == "clutter":
        lines.append(
            f"clearance {summary.clearance_rate * _PERCENT:.1f}% ({summary.objects_cleared}/{summary.objects_placed} "
            f"objects removed); false grasps on an empty table: {summary.false_empty_grasps} of "
            f"{summary.cleared_tables} cleared table(s)"
        )
    return "\n".join(lines)


def format_failures(failures: Sequence[tuple[str, str]]) -> str:
    """One line per trial or round that failed, ``(what, why)``: the reasons the table counts as errors."""
    return "\n".join(f"failed: {what}: {why}" for what, why in failures)


def summary_json(summary: TrialSummary, **extra: Any) -> dict[str, Any]:
    """The summary as a JSON-ready dict (``trials``, ``successes``, ``success_rate`` ...), plus ``extra``."""
    return {
        "scene": summary.scene,
        "trials": summary.trials,
        "attempts": summary.attempts,
        "successes": summary.successes,
        "success_rate": summary.success_rate,
        "detections": summary.detections,
        "picks_attempted": summary.picks_attempted,
        "objects_placed": summary.objects_placed,
        "objects_cleared": summary.objects_cleared,
        "clearance_rate": summary.clearance_rate,
        "cleared_tables": summary.cleared_tables,
        "false_empty_grasps": summary.false_empty_grasps,
        "errors": summary.errors,
        "mean_trial_s": summary.mean_trial_s,
        "objects": {row.name: {"attempts": row.attempts, "successes": row.successes} for row in summary.rows},
        **extra,
    }
