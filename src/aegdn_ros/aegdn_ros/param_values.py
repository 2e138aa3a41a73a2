"""Typed readers of node parameter values (a name → value mapping), shared by the nodes' pure validators.

Each returns the value with its Python type or raises :class:`ParameterError` naming the parameter.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from aegdn_core.errors import InputError

__all__ = [
    "ParameterError",
    "read_choice",
    "read_flag",
    "read_integer",
    "read_integers",
    "read_number",
    "read_numbers",
    "read_string",
]


class ParameterError(InputError):
    """A parameter value a node cannot use; the message names the parameter."""


def read_integer(
    values: Mapping[str, Any], name: str, low: int, high: int | None = None, step: int = 1
) -> int:  # fmt: skip
    """An integer parameter in ``[low, high]`` (no upper bound when None), ``step`` apart from ``low``."""
    value = values[name]
    is_integer = isinstance(value, int) and not isinstance(value, bool)
    if high is None:
        if not is_integer or value < low:
            raise ParameterError(f"parameter {name!r} must be an integer >= {low}, got {value!r}")
        return value
    if not is_integer:
        raise ParameterError(f"parameter {name!r} must be an integer, got {value!r}")
    if not (low <= value <= high and (value - low) % step == 0):
        raise ParameterError(f"parameter {name!r} must lie in [{low}, {high}] in steps of {step}, got {value}")
    return value


def read_number(values: Mapping[str, Any], name: str, low: float = -math.inf, high: float = math.inf) -> float:
    """A finite number in ``[low, high]`` (integers accepted, booleans refused)."""
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ParameterError(f"parameter {name!r} must be a finite number, got {value!r}")
    if not low <= value <= high:
        raise ParameterError(f"parameter {name!r} must lie in [{low}, {high}], got {value}")
    return float(value)


def _items(value: Any) -> list[Any] | None:
    return list(value) if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str) else None


def read_numbers(values: Mapping[str, Any], name: str, length: int, what: str = "") -> tuple[float, ...]:
    """Exactly ``length`` finite numbers; ``what`` names their layout in the message (e.g. ``[x, y, z]``)."""
    value = values[name]
    items = _items(value)
    if (
        items is None
        or len(items) != length
        or any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in items)
    ):
        layout = f"{what} ({length} numbers)" if what else f"{length} finite numbers"
        raise ParameterError(f"parameter {name!r} must be {layout}, got {value!r}")
    return tuple(float(v) for v in items)


def read_integers(values: Mapping[str, Any], name: str, length: int) -> tuple[int, ...]:
    """Exactly ``length`` integers (booleans refused)."""
    value = values[name]
    items = _items(value)
    if items is None or len(items) != length or any(isinstance(v, bool) or not isinstance(v, int) for v in items):
        raise ParameterError(f"parameter {name!r} must be {length} integers, got {value!r}")
    return tuple(int(v) for v in items)


def read_choice(values: Mapping[str, Any], name: str, allowed: Sequence[str]) -> str:
    """One of the ``allowed`` strings."""
    value = values[name]
    if not isinstance(value, str) or value not in allowed:
        raise ParameterError(f"parameter {name!r} must be one of {list(allowed)}, got {value!r}")
    return value


def read_string(values: Mapping[str, Any], name: str, allow_empty: bool = True) -> str:
    """A string; with ``allow_empty`` False, a non-empty one."""
    value = values[name]
    if not isinstance(value, str) or not (value or allow_empty):
        kind = "a string" if allow_empty else "a non-empty string"
        raise ParameterError(f"parameter {name!r} must be {kind}, got {value!r}")
    return value


def read_flag(values: Mapping[str, Any], name: str) -> bool:
    """A boolean parameter."""
    value = values[name]
    if not isinstance(value, bool):
        raise ParameterError(f"parameter {name!r} must be true or false, got {value!r}")
    return value
