"""From the network's four output maps to grasps in original-image pixels (SPEC §1, §5).

The network predicts, per pixel of its ``S x S`` input, a quality ``Q``, ``cos 2θ``, ``sin 2θ``
and a width ``w / WIDTH_SCALE_PX``. Decoding smooths ``Q`` and the width, smooths ``cos 2θ`` and
``sin 2θ`` *before* taking the angle (smoothing θ itself averages 89° and -89° into 0°), and
finds grasps at local maxima of the smoothed quality. Grasps come back in the ORIGINAL image's
pixels: the crop and resize of :class:`~aegdn_core.preprocess.CropResize` are undone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import maximum_filter

from aegdn_core.errors import InputError
from aegdn_core.grasp import DetectedGrasp, GraspRectangle
from aegdn_core.preprocess import CropResize

__all__ = [
    "WIDTH_SCALE_PX",
    "DecodedMaps",
    "PostprocessConfig",
    "best_grasp",
    "decode_maps",
    "detect_grasps",
    "grasps_from_decoded",
]

WIDTH_SCALE_PX = 150.0
"""The width map holds the opening divided by this many pixels (targets clip at 150 px)."""

_HALF_PI_INSIDE_F32 = float(np.nextafter(np.float32(math.pi / 2), np.float32(0.0)))
"""The largest float32 below pi/2."""


@dataclass(frozen=True)
class PostprocessConfig:
    """Settings of map decoding and peak finding; defaults are those of SPEC §5 except ``quality_sigma_px``.

    ``quality_sigma_px`` is 8 instead of SPEC's 2: with our 180 px input and small objects the
    wider blur moves the peak from the rim of the graspable region to its middle, and the shipped
    weights' top-1 grasps then held with the arm on 170 instead of 148 of 200 validation views
    (``physics_eval``; weights/README.md). A sigma of 0 switches that smoothing off.
    ``ignore_border_px`` network pixels along each edge of
    the quality map can never hold a grasp: the outermost outputs see mostly padding, and a trained
    network can leave spurious maxima there (seen in the corner of our synthetic-trained maps).
    """

    quality_sigma_px: float = 8.0
    angle_sigma_px: float = 2.0
    width_sigma_px: float = 1.0
    min_peak_distance_px: int = 20
    quality_threshold: float = 0.2
    max_grasps: int = 5
    width_scale_px: float = WIDTH_SCALE_PX
    jaw_to_opening_ratio: float = 0.5
    ignore_border_px: int = 0

    def __post_init__(self) -> None:
        if self.ignore_border_px < 0:
            raise InputError(f"ignore_border_px must be >= 0, got {self.ignore_border_px}")
        for name in ("quality_sigma_px", "angle_sigma_px", "width_sigma_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise InputError(f"{name} must be finite and non-negative, got {value}")
        if self.min_peak_distance_px < 1:
            raise InputError(f"min_peak_distance_px must be at least 1, got {self.min_peak_distance_px}")
        if not math.isfinite(self.quality_threshold):
            raise InputError(f"quality_threshold must be finite, got {self.quality_threshold}")
        if self.max_grasps < 1:
            raise InputError(f"max_grasps must be at least 1, got {self.max_grasps}")
        for name in ("width_scale_px", "jaw_to_opening_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InputError(f"{name} must be finite and positive, got {value}")


class DecodedMaps(NamedTuple):
    """Per-pixel grasps of the network input, each ``[S, S]`` float32."""

    quality: NDArray[np.float32]
    """Smoothed quality."""
    angle_rad: NDArray[np.float32]
    """Grasp axis angle in ``[-pi/2, pi/2)``."""
    opening_px: NDArray[np.float32]
    """Gripper opening in network-input pixels, ``>= 0``."""


def _as_map(values: ArrayLike, name: str) -> NDArray[np.float64]:
    array = np.asarray(values, dtype=np.float64)
    # Accept a bare map, a map with a channel axis, or a batch of one with a channel axis.
    while array.ndim > 2 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise InputError(f"{name} map must be [S, S], [1, S, S] or [1, 1, S, S], got {np.shape(values)}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} map contains non-finite values")
    return array


_GAUSSIAN_TRUNCATE_SIGMAS = 4.0
"""The kernel reaches this many sigmas each side (SciPy's ``gaussian_filter`` default, which SPEC's smoothing uses)."""


def _smooth(array: NDArray[np.float64], sigma_px: float) -> NDArray[np.float64]:
    """SciPy's ``gaussian_filter`` (reflected edges, 4 sigmas), computed by OpenCV: the same values to 1e-15,
    in under half the time (2.6 -> 1.3 ms for the four 180 px maps of a frame on an AMD EPYC)."""
    if sigma_px <= 0.0:
        return array.copy()
    radius = int(_GAUSSIAN_TRUNCATE_SIGMAS * sigma_px + 0.5)
    size = 2 * radius + 1
    smoothed = cv2.GaussianBlur(array, (size, size), sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_REFLECT)
    return np.asarray(smoothed, dtype=np.float64)


def decode_maps(
    quality: ArrayLike,
    cos2: ArrayLike,
    sin2: ArrayLike,
    width: ArrayLike,
    config: PostprocessConfig,
) -> DecodedMaps:
    """Smoothed quality, angle and opening ``[S, S]`` from the raw network maps.

    Each input is ``[S, S]``, ``[1, S, S]`` or ``[1, 1, S, S]``; all must have the same size.
    Inputs are not modified.
    """
    maps = {
        name: _as_map(values, name)
        for name, values in (("quality", quality), ("cos2", cos2), ("sin2", sin2), ("width", width))
    }
    shapes = {name: array.shape for name, array in maps.items()}
    if len(set(shapes.values())) > 1:
        raise InputError(f"output maps differ in size: {shapes}")
    smoothed_quality = _smooth(maps["quality"], config.quality_sigma_px)
    border = config.ignore_border_px
    if border > 0:
        inside = np.zeros(smoothed_quality.shape, dtype=bool)
        inside[border:-border, border:-border] = True
        smoothed_quality = np.where(inside, smoothed_quality, smoothed_quality.min())
    smoothed_cos = _smooth(maps["cos2"], config.angle_sigma_px)
    smoothed_sin = _smooth(maps["sin2"], config.angle_sigma_px)
    angle = np.arctan2(smoothed_sin, smoothed_cos) / 2.0
    # arctan2 / 2 lies in [-pi/2, pi/2]; fold +pi/2 onto -pi/2, the same grasp axis, then keep
    # inside the range after rounding to float32 (float32(pi/2) is just above pi/2).
    angle = np.where(angle >= math.pi / 2, angle - math.pi, angle)
    angle = np.clip(angle, -_HALF_PI_INSIDE_F32, _HALF_PI_INSIDE_F32)
    # A negative width output has no physical meaning; it is read as a closed gripper.
    opening = np.maximum(_smooth(maps["width"], config.width_sigma_px), 0.0) * config.width_scale_px
    return DecodedMaps(
        quality=smoothed_quality.astype(np.float32),
        angle_rad=angle.astype(np.float32),
        opening_px=opening.astype(np.float32),
    )


def _grasp_at(
    decoded: DecodedMaps,
    row: int,
    column: int,
    config: PostprocessConfig,
    crop: CropResize | None,
) -> DetectedGrasp:
    x, y = float(column), float(row)
    opening = float(decoded.opening_px[row, column])
    if crop is not None:
        x, y = crop.to_image(x, y)
        opening = crop.length_to_image(opening)
    rectangle = GraspRectangle(
        center_x=x,
        center_y=y,
        angle_rad=float(decoded.angle_rad[row, column]),
        opening_px=opening,
        jaw_px=opening * config.jaw_to_opening_ratio,
    )
    return DetectedGrasp(rectangle=rectangle, quality=float(decoded.quality[row, column]))


def _peak_pixels(quality: NDArray[np.float32], config: PostprocessConfig) -> list[tuple[int, int]]:
    """Rows and columns of the local maxima above threshold, best first, spaced apart.

    A pixel is a candidate when it equals the maximum of its ``(2d+1) x (2d+1)`` window, so no
    higher pixel lies within ``d`` (Chebyshev distance). Plateaus give several equal
    candidates; a greedy pass keeps the first of them in quality order and drops any candidate
    within ``d`` of a kept one.
    """
    distance = config.min_peak_distance_px
    window_max = maximum_filter(quality, size=2 * distance + 1, mode="nearest")
    candidates = np.argwhere((quality == window_max) & (quality > config.quality_threshold))
    # Stable sort: ties keep row-major order, so results are deterministic.
    order = np.argsort(-quality[candidates[:, 0], candidates[:, 1]], kind="stable")
    kept: list[tuple[int, int]] = []
    for row, column in candidates[order]:
        if all(max(abs(row - r), abs(column - c)) > distance for r, c in kept):
            kept.append((int(row), int(column)))
            if len(kept) == config.max_grasps:
                break
    return kept


def detect_grasps(
    quality: ArrayLike,
    cos2: ArrayLike,
    sin2: ArrayLike,
    width: ArrayLike,
    config: PostprocessConfig,
    crop: CropResize | None = None,
) -> list[DetectedGrasp]:
    """Grasps at the local maxima of smoothed quality, highest quality first.

    At most ``config.max_grasps`` grasps, each with quality above ``config.quality_threshold``
    and more than ``config.min_peak_distance_px`` network pixels (Chebyshev) from every other.
    With ``crop``, centres and lengths are in original-image pixels; the angle is unchanged
    because the crop and resize scale both axes alike. Without it, network-input pixels.
    """
    return grasps_from_decoded(decode_maps(quality, cos2, sin2, width, config), config, crop)


def grasps_from_decoded(
    decoded: DecodedMaps, config: PostprocessConfig, crop: CropResize | None = None
) -> list[DetectedGrasp]:
    """:func:`detect_grasps` on maps already decoded (for a caller that also needs the decoded maps)."""
    return [_grasp_at(decoded, row, column, config, crop) for row, column in _peak_pixels(decoded.quality, config)]


def best_grasp(
    quality: ArrayLike,
    cos2: ArrayLike,
    sin2: ArrayLike,
    width: ArrayLike,
    config: PostprocessConfig,
    crop: CropResize | None = None,
) -> DetectedGrasp:
    """The top-1 grasp: at the argmax of smoothed quality, whatever its value (for evaluation)."""
    decoded = decode_maps(quality, cos2, sin2, width, config)
    row, column = np.unravel_index(int(np.argmax(decoded.quality)), decoded.quality.shape)
    return _grasp_at(decoded, int(row), int(column), config, crop)
