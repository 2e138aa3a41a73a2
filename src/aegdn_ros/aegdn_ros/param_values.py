"""Typed readers of node parameter values (a name → value mapping), shared by the nodes' pure validators.

Each returns the value with its Python type or raises :class:`~aegdn_core.errors.InputError` naming the parameter.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from aegdn_core.errors import InputError

__all__ = ["read_flag", "read_integer"]


def read_integer(values: Mapping[str, Any], name: str, low: int) -> int:
    """An integer parameter of at least ``low`` (booleans refused)."""
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise InputError(f"parameter {name!r} must be an integer >= {low}, got {value!r}")
    return value


def read_flag(values: Mapping[str, Any], name: str) -> bool:
    """A boolean parameter."""
    value = values[name]
    if not isinstance(value, bool):
        raise InputError(f"parameter {name!r} must be true or false, got {value!r}")
    return value
