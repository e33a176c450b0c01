"""North-up rasters over the world rectangle, bilinear sampling, and fractal noise.

Convention: world-local coordinates are metres east (x) and north (y) of the world's south-west
corner. A raster of resolution `res_m` covering the world has row 0 at the north edge and columns
increasing to the east; pixel (c, r) covers x ∈ [c·res, (c+1)·res), y ∈ [H − (r+1)·res, H − r·res)
where H is the world's north–south extent, so its centre is at continuous pixel (c + 0.5, r + 0.5).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Grid", "fractal_noise", "sample_bilinear", "sample_nearest", "stream_rng", "tileable_noise"]


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """An independent generator for one named part of the world (`"terrain"`, `"route/3"`, …).

    The same (seed, stream) always gives the same numbers, whatever else was drawn before, so parts
    of a world can be generated in any order or in different processes.
    """
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(stream.encode())])


@dataclass(frozen=True)
class Grid:
    """A north-up raster geometry over the world rectangle.

    Attributes:
        res_m: pixel side in metres.
        width_px, height_px: raster size (columns east, rows south).
        height_m: north–south extent of the world (the y of row 0's north edge).
    """

    res_m: float
    width_px: int
    height_px: int
    height_m: float

    @staticmethod
    def covering(size_m: tuple[float, float], res_m: float) -> Grid:
        """The grid of `res_m` pixels covering a world of `size_m` = (east–west, north–south) metres."""
        return Grid(res_m, int(round(size_m[0] / res_m)), int(round(size_m[1] / res_m)), float(size_m[1]))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height_px, self.width_px)

    def to_px(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates (col, row) of world-local points; pixel centres at +0.5."""
        return np.asarray(x) / self.res_m, (self.height_m - np.asarray(y)) / self.res_m

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World-local (x (W,), y (H,)) of the pixel centres of the columns and rows."""
        x = (np.arange(self.width_px) + 0.5) * self.res_m
        y = self.height_m - (np.arange(self.height_px) + 0.5) * self.res_m
        return x, y


def sample_bilinear(raster: np.ndarray, grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W) or (H, W, C) raster at world-local points (clamped at the border).

    Args:
        raster: values on `grid`.
        grid: its geometry.
        x, y: world-local coordinates (any equal shapes), metres.

    Returns:
        float32 samples of shape x.shape (+ (C,)).
    """
    col, row = grid.to_px(x, y)
    u = np.clip(col.astype(np.float32) - 0.5, 0.0, grid.width_px - 1.001)
    v = np.clip(row.astype(np.float32) - 0.5, 0.0, grid.height_px - 1.001)
    c0 = u.astype(np.int32)
    r0 = v.astype(np.int32)
    fu = u - c0
    fv = v - r0
    width = grid.width_px
    flat = raster.reshape(grid.height_px * width, -1) if raster.ndim == 3 else raster.reshape(-1)
    i00 = r0 * width + c0
    v00 = flat[i00].astype(np.float32)
    v01 = flat[i00 + 1].astype(np.float32)
    v10 = flat[i00 + width].astype(np.float32)
    v11 = flat[i00 + width + 1].astype(np.float32)
    if raster.ndim == 3:
        fu = fu[..., None]
        fv = fv[..., None]
    top = v00 + (v01 - v00) * fu
    bottom = v10 + (v11 - v10) * fu
    return top + (bottom - top) * fv


def sample_nearest(raster: np.ndarray, grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nearest-pixel samples of a raster at world-local points (clamped at the border)."""
    col, row = grid.to_px(x, y)
    c = np.clip(col.astype(np.int32), 0, grid.width_px - 1)
    r = np.clip(row.astype(np.int32), 0, grid.height_px - 1)
    return raster[r, c]


def fractal_noise(
    shape: tuple[int, int], scale_px: float, octaves: int, persistence: float, rng: np.random.Generator
) -> np.ndarray:
    """Multi-octave value noise: zero mean, unit standard deviation, float32 of `shape`.

    Octave k is Gaussian white noise on a lattice of spacing `scale_px / 2^k`, upsampled bicubically,
    weighted by `persistence^k`; octaves finer than 2 px are skipped.
    """
    height, width = shape
    out = np.zeros(shape, np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        step = scale_px / 2.0**octave
        if step < 2.0:
            break
        lattice_h = int(np.ceil(height / step)) + 3
        lattice_w = int(np.ceil(width / step)) + 3
        lattice = rng.standard_normal((lattice_h, lattice_w)).astype(np.float32)
        up = cv2.resize(lattice, (int(lattice_w * step), int(lattice_h * step)), interpolation=cv2.INTER_CUBIC)
        off_r = int(rng.integers(0, max(1, int(step))))
        off_c = int(rng.integers(0, max(1, int(step))))
        out += amplitude * up[off_r : off_r + height, off_c : off_c + width]
        amplitude *= persistence
    out -= out.mean()
    std = float(out.std())
    return out / std if std > 0 else out


def tileable_noise(size_px: int, scale_px: float, rng: np.random.Generator, beta: float = 1.6) -> np.ndarray:
    """Periodic (tileable) fractal noise by spectral synthesis: (size, size) float32, mean 0, std 1.

    The power spectrum falls as 1/f^beta above the frequency 1/`scale_px` and is flat below it.
    """
    white = rng.standard_normal((size_px, size_px)).astype(np.float32)
    f = np.fft.fftfreq(size_px).astype(np.float32)
    radius = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    radius = np.maximum(radius, 1.0 / scale_px)
    spectrum = np.fft.fft2(white) * radius ** (-beta / 2.0)
    noise = np.real(np.fft.ifft2(spectrum)).astype(np.float32)
    noise -= noise.mean()
    return noise / noise.std()
