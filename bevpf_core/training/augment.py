"""Training augmentations: colour jitter, depth dropout, map-resolution jitter, crop-centre jitter.

All take a `numpy.random.Generator`; none touches the global random state. Images are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from bevpf_core.geo.geomap import GeoMap

__all__ = ["ResampledCrop", "color_jitter", "crop_center_offset", "depth_dropout", "resampled_crop"]

# RGB → YIQ (NTSC); the hue of a colour is its angle in the (I, Q) plane.
_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=np.float32)
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ).astype(np.float32)
_LUMA = _RGB_TO_YIQ[0]


def color_jitter(image: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast, saturation and hue, in that order (the authors' ranges × `strength`).

    Factors: brightness and contrast in [1 − 0.2·s, 1 + 0.2·s], saturation in [1 − 0.5·s, 1 + 0.5·s]
    (each clamped at 0), hue rotated by up to ±0.1·s of a turn in the YIQ chroma plane.

    Args:
        image: (H, W, 3) uint8 RGB.
        strength: s ≥ 0; 0 returns the image unchanged.
        rng: the random generator (four draws).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    if strength <= 0:
        return image
    brightness, contrast, saturation = (
        max(0.0, 1.0 + rng.uniform(-a, a) * strength) for a in (0.2, 0.2, 0.5)
    )
    hue_turns = rng.uniform(-0.1, 0.1) * strength
    x = image.astype(np.float32) * (brightness / 255.0)
    luma = x @ _LUMA  # (H, W)
    x = (x - luma.mean()) * contrast + luma.mean()
    luma = x @ _LUMA
    x = (x - luma[..., None]) * saturation + luma[..., None]
    if hue_turns:
        c, s = math.cos(2 * math.pi * hue_turns), math.sin(2 * math.pi * hue_turns)
        rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=np.float32)
        x = x @ (_YIQ_TO_RGB @ rot @ _RGB_TO_YIQ).T
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_dropout(depth_m: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """A copy of `depth_m` (metres) with a share `rate` of its pixels set to 0 (invalid)."""
    if rate <= 0:
        return depth_m
    return np.where(rng.random(depth_m.shape) < rate, np.float32(0.0), depth_m).astype(np.float32)


def crop_center_offset(max_px: float, res_m_per_px: float, rng: np.random.Generator) -> np.ndarray:
    """(2,) float64 map-frame offset (metres) of the crop centre from the true position: uniform in
    ±`max_px` crop pixels per axis, at the crop's resolution."""
    return rng.uniform(-max_px, max_px, size=2) * res_m_per_px


class ResampledCrop:
    """A north-up square aerial crop at a chosen resolution.

    Attributes:
        image: (S, S, 3) uint8 RGB, row 0 north.
        valid: (S, S) bool, pixels with map imagery.
        T_local_crop: (3, 3) float64 continuous crop pixel (col, row) → map-local metres.
        T_crop_local: (3, 3) float64, its inverse.
        res_m_per_px: metres per crop pixel.
    """

    __slots__ = ("T_crop_local", "T_local_crop", "image", "res_m_per_px", "valid")

    def __init__(self, image: np.ndarray, valid: np.ndarray, T_local_crop: np.ndarray, res_m_per_px: float) -> None:
        self.image = image
        self.valid = valid
        self.T_local_crop = T_local_crop
        self.T_crop_local = np.linalg.inv(T_local_crop)
        self.res_m_per_px = float(res_m_per_px)


def resampled_crop(geomap: GeoMap, center_local_xy: np.ndarray, size_px: int, res_m_per_px: float) -> ResampledCrop:
    """A `size_px`² crop around a map-local point, resampled to about `res_m_per_px`.

    The map is cropped on its own pixel grid (`GeoMap.crop`) over n × n pixels, n = round(size_px ·
    res / res_map), and resized to size_px² (area averaging when shrinking, bilinear when enlarging),
    so the resolution used is exactly `n · res_map / size_px` (within half a map pixel per crop of the
    request) and the pixel grid stays aligned with the map's.

    Args:
        geomap: the orthophoto.
        center_local_xy: (2,) map-local metres (the crop is snapped to map pixels; see `GeoMap.crop`).
        size_px: side S of the output crop.
        res_m_per_px: the wanted resolution.

    Returns:
        The crop; its `res_m_per_px` is the resolution actually used.
    """
    res_map = geomap.res_m_per_px
    n = max(1, int(round(size_px * res_m_per_px / res_map)))
    crop = geomap.crop(np.asarray(center_local_xy, dtype=np.float64), n)
    if n == size_px:
        return ResampledCrop(crop.image, crop.valid, crop.T_local_crop, res_map)
    interp = cv2.INTER_AREA if n > size_px else cv2.INTER_LINEAR
    image = cv2.resize(crop.image, (size_px, size_px), interpolation=interp)
    valid = cv2.resize(crop.valid.astype(np.uint8), (size_px, size_px), interpolation=cv2.INTER_NEAREST).astype(bool)
    scale = n / size_px  # crop pixels → map pixels
    T_local_crop = crop.T_local_crop @ np.diag([scale, scale, 1.0])
    return ResampledCrop(image, valid, T_local_crop, res_map * scale)
