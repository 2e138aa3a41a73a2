"""Test-time symmetry averaging: run the network on turned and mirrored copies of a view and merge.

A top-down grasp view has no preferred orientation, so the maps of a quarter-turned or mirrored
input, turned back, should equal the maps of the input. A trained network only approximates that;
averaging over the copies cancels much of its orientation-dependent error, above all in the angle
(measured in ``weights/README.md``). Every copy is one of the eight symmetries of the square:
an optional transpose, then optional flips of rows and columns.

Quality and width are scalar fields and are only moved back. The angle field also changes:
mirroring one axis takes a grasp axis at ``θ`` to ``-θ`` (``sin 2θ`` changes sign) and swapping the
axes takes it to ``π/2 - θ`` (``cos 2θ`` changes sign), whatever the image's angle convention.
``cos 2θ`` and ``sin 2θ`` are averaged as a vector, so copies that disagree shorten it rather
than drag the angle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple, get_args

import torch
from torch import Tensor

from aegdn_core.errors import InputError

__all__ = ["DEFAULT_SYMMETRY", "SYMMETRY_SETS", "Symmetry", "SymmetrySet", "symmetric_forward", "symmetries"]

SymmetrySet = Literal["none", "rotations", "dihedral"]
SYMMETRY_SETS: tuple[str, ...] = get_args(SymmetrySet)
DEFAULT_SYMMETRY: SymmetrySet = "none"
"""What detection uses unless told otherwise. The shipped weights are trained to give the four-copy average in
one pass (``docs/one_pass_distillation``): with the arm on 200 held-out scenes they held 157 in one pass, where
their teacher held 146 with the four copies and 140 without, and on the YCB benchmark's isolated objects 64 of 107
against the teacher's 66 of 102 with four copies; one pass is a quarter of the work a frame set."""


class Symmetry(NamedTuple):
    """One symmetry of the square: transpose first (if set), then flip rows, then flip columns."""

    transpose: bool
    flip_rows: bool
    flip_columns: bool

    def apply(self, array: Tensor) -> Tensor:
        """This symmetry applied to the last two axes of ``array``."""
        if self.transpose:
            array = array.transpose(-1, -2)
        dims = [d for d, flip in ((-2, self.flip_rows), (-1, self.flip_columns)) if flip]
        return array.flip(dims) if dims else array

    def undo(self, array: Tensor) -> Tensor:
        """The inverse of :meth:`apply` on the last two axes (flips first, then transpose)."""
        dims = [d for d, flip in ((-2, self.flip_rows), (-1, self.flip_columns)) if flip]
        if dims:
            array = array.flip(dims)
        return array.transpose(-1, -2) if self.transpose else array

    @property
    def cos2_sign(self) -> float:
        return -1.0 if self.transpose else 1.0

    @property
    def sin2_sign(self) -> float:
        return -1.0 if self.flip_rows != self.flip_columns else 1.0


_IDENTITY = Symmetry(False, False, False)
# The quarter turns: identity, transpose + flip columns (90°), both flips (180°), transpose + flip rows (270°).
_ROTATIONS = (_IDENTITY, Symmetry(True, False, True), Symmetry(False, True, True), Symmetry(True, True, False))
# The mirrors: flip rows, flip columns, transpose, and the anti-transpose.
_MIRRORS = (
    Symmetry(False, True, False),
    Symmetry(False, False, True),
    Symmetry(True, False, False),
    Symmetry(True, True, True),
)


def symmetries(which: SymmetrySet) -> tuple[Symmetry, ...]:
    """The copies a set averages over: 1, 4 (quarter turns) or 8 (turns and mirrors)."""
    if which == "none":
        return (_IDENTITY,)
    if which == "rotations":
        return _ROTATIONS
    if which == "dihedral":
        return _ROTATIONS + _MIRRORS
    raise InputError(f"symmetry set must be one of {', '.join(SYMMETRY_SETS)}, got {which!r}")


def symmetric_forward(
    run: Callable[[Tensor], tuple[Tensor, ...]], batch: Tensor, group: tuple[Symmetry, ...]
) -> tuple[Tensor, ...]:
    """The network's four maps ``[N, 1, S, S]`` (quality, cos 2θ, sin 2θ, width) for ``batch`` ``[N, C, S, S]``,
    averaged over the copies of ``group``.

    ``run`` maps a batch to the four maps; all copies go through it as one batch of ``len(group) * N``.
    With the identity alone, ``run``'s own output comes back unchanged.
    """
    if batch.ndim != 4 or batch.shape[-1] != batch.shape[-2]:
        raise InputError(f"symmetry averaging needs square [N, C, S, S] inputs, got {tuple(batch.shape)}")
    if group == (_IDENTITY,):
        return tuple(run(batch))
    outputs = run(torch.cat([g.apply(batch) for g in group]))
    if len(outputs) != 4:
        raise InputError(f"expected four output maps (quality, cos 2θ, sin 2θ, width), got {len(outputs)}")
    merged = []
    for position, output in enumerate(outputs):
        copies = output.float().chunk(len(group))
        total = torch.zeros_like(copies[0])
        for g, copy in zip(group, copies, strict=True):
            sign = g.cos2_sign if position == 1 else g.sin2_sign if position == 2 else 1.0
            total += sign * g.undo(copy)
        merged.append(total / len(group))
    return tuple(merged)
