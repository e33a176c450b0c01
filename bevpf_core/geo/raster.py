"""Where a `GeoMap`'s pixels live, read by windows: an in-memory array or a GeoTIFF, with a block cache.

A `GeoMap` never holds a whole large raster. It asks a `PixelSource` for windows — at full resolution
(level 0) or decimated by `2**level` (level k: one pixel per `2**k × 2**k` map pixels) — through a
`BlockCache`: the map is cut into `BLOCK_PX`-square blocks per level, each decoded once and kept under
a byte budget, least recently used first out.

- `ArraySource`: numpy arrays (maps built in memory, tests, the synthetic world). Decimated levels are
  area averages (`cv2.INTER_AREA`) of the colours; a decimated pixel is valid when at least half of the
  map pixels it covers are.
- `FileSource`: a north-up UTM GeoTIFF on disk (RGB, RGBA, grey, grey + alpha; GDAL's dataset mask for
  validity). Windows are read with rasterio; decimated reads (`out_shape` smaller than the window) use
  the file's overviews when it has them (GDAL picks the overview level; `bevpf map prepare` writes
  them), else GDAL decimates the full-resolution pixels, which is slow on a large map and logged once.
  GDAL's own block cache is capped (`GDAL_CACHEMAX_MB`) so that reading does not grow the process.

Convention: a window is `(col0, row0, width, height)` in the pixels of its level, row 0 north; level-k
pixel `(c, r)` covers map pixels `[c·2^k, (c+1)·2^k) × [r·2^k, (r+1)·2^k)`; a level's shape is
`ceil(H / 2^k) × ceil(W / 2^k)`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.windows import Window

from bevpf_core.geo.geotiff import inspect_geotiff, open_geotiff

__all__ = [
    "BLOCK_PX",
    "DEFAULT_CACHE_MB",
    "GDAL_CACHEMAX_MB",
    "ArraySource",
    "BlockCache",
    "FileSource",
    "PixelSource",
    "level_shape",
]

_log = logging.getLogger(__name__)

BLOCK_PX = 512
"""Side of a cached block, in the pixels of its level (the tile size `bevpf map prepare` writes)."""

DEFAULT_CACHE_MB = 256.0
"""Default byte budget of a map's decoded-block cache (`MapConfig.block_cache_mb`)."""

GDAL_CACHEMAX_MB = 64
"""Cap of GDAL's own raster block cache while a `FileSource` reads (GDAL's default is 5 % of RAM)."""


def level_shape(shape: tuple[int, int], level: int) -> tuple[int, int]:
    """(H, W) of the map at `level` (each side divided by `2**level`, rounded up)."""
    step = 1 << level
    return (-(-shape[0] // step), -(-shape[1] // step))


class PixelSource(Protocol):
    """Reads an in-bounds window of a north-up raster, at its full resolution or decimated."""

    shape: tuple[int, int]

    def read(self, col0: int, row0: int, width: int, height: int, level: int) -> tuple[np.ndarray, np.ndarray]:
        """The level-`level` window: `(image (h, w, 3) uint8, valid (h, w) bool)`, `image` 0 where invalid.

        The window lies inside `level_shape(shape, level)`.
        """
        ...


class ArraySource:
    """A raster held as numpy arrays (read-only views are kept; nothing is copied)."""

    def __init__(self, image: np.ndarray, valid: np.ndarray) -> None:
        self.image = image
        self.valid = valid
        self.shape = (int(image.shape[0]), int(image.shape[1]))

    def read(self, col0: int, row0: int, width: int, height: int, level: int) -> tuple[np.ndarray, np.ndarray]:
        step = 1 << level
        if step == 1:
            return (self.image[row0 : row0 + height, col0 : col0 + width],
                    self.valid[row0 : row0 + height, col0 : col0 + width])
        r0, c0 = row0 * step, col0 * step
        r1, c1 = min((row0 + height) * step, self.shape[0]), min((col0 + width) * step, self.shape[1])
        image, valid = self.image[r0:r1, c0:c1], self.valid[r0:r1, c0:c1]
        size = (width, height)  # cv2's (w, h); the last row / column may cover fewer map pixels
        small = cv2.resize(np.ascontiguousarray(image), size, interpolation=cv2.INTER_AREA)
        share = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        ok = share >= 0.5
        # Average only the valid pixels' colours: invalid ones are 0 and would darken the edges.
        scale = np.where(ok, 1.0 / np.maximum(share, 1e-6), 0.0)[..., None]
        return np.clip(small * scale + 0.5, 0, 255).astype(np.uint8), ok


class FileSource:
    """A north-up UTM GeoTIFF read by windows with rasterio (one open dataset, reads serialised).

    A forked child process (a DataLoader worker) reopens the file on its first read: a GDAL handle and
    its file offset must not be shared between processes.

    Args:
        path: a north-up UTM GeoTIFF (checked with `bevpf_core.geo.geotiff.inspect_geotiff`: `info`).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()  # a GDAL dataset handle is not thread-safe
        self._dataset = open_geotiff(self.path)
        self._pid = os.getpid()
        self.info = inspect_geotiff(self._dataset, self.path)
        self.bands = self.info.bands
        self.transform = self._dataset.transform
        self.shape = (int(self._dataset.height), int(self._dataset.width))
        self.overviews: tuple[int, ...] = self.info.overviews
        self._warned_no_overview = False

    def read(self, col0: int, row0: int, width: int, height: int, level: int) -> tuple[np.ndarray, np.ndarray]:
        step = 1 << level
        r0, c0 = row0 * step, col0 * step
        w0 = min((col0 + width) * step, self.shape[1]) - c0
        h0 = min((row0 + height) * step, self.shape[0]) - r0
        window = Window(c0, r0, w0, h0)
        grey = self.bands[0] == self.bands[1] == self.bands[2]
        indexes = [self.bands[0]] if grey else list(self.bands)
        if step > 1 and not self._warned_no_overview and not any(f <= step for f in self.overviews):
            self._warned_no_overview = True
            _log.warning("%s has no overviews: zoomed-out reads decimate full-resolution pixels (slow on a "
                         "large map); `bevpf map prepare` writes a copy with overviews", self.path)
        if self._pid != os.getpid():  # a forked child (a DataLoader worker): the parent's handle is not its own
            self._lock, self._dataset, self._pid = threading.Lock(), rasterio.open(self.path), os.getpid()
        with self._lock, rasterio.Env(GDAL_CACHEMAX=GDAL_CACHEMAX_MB):
            colour = self._dataset.read(indexes, window=window, out_shape=(len(indexes), height, width),
                                        resampling=Resampling.average if step > 1 else Resampling.nearest)
            mask = self._dataset.dataset_mask(window=window, out_shape=(height, width))
        valid = mask >= 128
        image = np.repeat(colour[0][:, :, None], 3, axis=2) if grey else np.ascontiguousarray(np.moveaxis(colour, 0, -1))
        image[~valid] = 0
        return image, valid

    def close(self) -> None:
        """Close the dataset (later reads fail)."""
        with self._lock:
            self._dataset.close()


class BlockCache:
    """Least-recently-used decoded blocks of one `PixelSource`, under a byte budget; thread-safe.

    Args:
        source: where blocks are read from.
        budget_mb: most bytes (MiB) of decoded blocks kept; at least one block is always kept.
    """

    def __init__(self, source: PixelSource, budget_mb: float = DEFAULT_CACHE_MB) -> None:
        if not (math.isfinite(budget_mb) and budget_mb >= 0):
            raise ValueError(f"block cache budget must be a non-negative number of MiB, got {budget_mb!r}")
        self.source = source
        self.budget_bytes = int(budget_mb * 2**20)
        self._blocks: OrderedDict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._loading: dict[tuple[int, int, int], threading.Event] = {}
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        """Bytes of decoded blocks held now."""
        return self._bytes

    def block(self, level: int, bx: int, by: int) -> tuple[np.ndarray, np.ndarray]:
        """Block `(bx, by)` of `level` (read-only arrays; smaller at the level's east and south edges)."""
        key = (level, bx, by)
        while True:
            with self._lock:
                hit = self._blocks.get(key)
                if hit is not None:
                    self._blocks.move_to_end(key)
                    self.hits += 1
                    return hit
                pending = self._loading.get(key)
                if pending is None:  # this thread reads it; others asking meanwhile wait for it
                    self._loading[key] = threading.Event()
                    self.misses += 1
                    break
            pending.wait()
        try:
            block = self._read(level, bx, by)
        finally:
            with self._lock:
                self._loading.pop(key).set()
        with self._lock:
            self._blocks[key] = block
            self._bytes += block[0].nbytes + block[1].nbytes
            while self._bytes > self.budget_bytes and len(self._blocks) > 1:
                _, (image, valid) = self._blocks.popitem(last=False)
                self._bytes -= image.nbytes + valid.nbytes
        return block

    def _read(self, level: int, bx: int, by: int) -> tuple[np.ndarray, np.ndarray]:
        height, width = level_shape(self.source.shape, level)
        c0, r0 = bx * BLOCK_PX, by * BLOCK_PX
        image, valid = self.source.read(c0, r0, min(BLOCK_PX, width - c0), min(BLOCK_PX, height - r0), level)
        image, valid = np.array(image), np.array(valid)  # own copies: a source may hand out views
        image.setflags(write=False)
        valid.setflags(write=False)
        return image, valid

    def read(self, col0: int, row0: int, width: int, height: int, level: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """A window of `level` assembled from blocks; parts beyond the raster are 0 / False."""
        image = np.zeros((height, width, 3), dtype=np.uint8)
        valid = np.zeros((height, width), dtype=bool)
        for (bx, by), window, in_block in self._overlaps(col0, row0, width, height, level):
            block_image, block_valid = self.block(level, bx, by)
            image[window] = block_image[in_block]
            valid[window] = block_valid[in_block]
        return image, valid

    def _overlaps(self, col0: int, row0: int, width: int, height: int, level: int) -> Iterator[
            tuple[tuple[int, int], tuple[slice, slice], tuple[slice, slice]]]:
        """`((bx, by), slices in the window, slices in the block)` of every block the window overlaps."""
        level_h, level_w = level_shape(self.source.shape, level)
        c_lo, c_hi = max(col0, 0), min(col0 + width, level_w)
        r_lo, r_hi = max(row0, 0), min(row0 + height, level_h)
        if c_lo >= c_hi or r_lo >= r_hi:
            return
        for by in range(r_lo // BLOCK_PX, (r_hi - 1) // BLOCK_PX + 1):
            for bx in range(c_lo // BLOCK_PX, (c_hi - 1) // BLOCK_PX + 1):
                bc0, br0 = bx * BLOCK_PX, by * BLOCK_PX
                a_c, b_c = max(c_lo, bc0), min(c_hi, bc0 + BLOCK_PX)
                a_r, b_r = max(r_lo, br0), min(r_hi, br0 + BLOCK_PX)
                yield ((bx, by), (slice(a_r - row0, b_r - row0), slice(a_c - col0, b_c - col0)),
                       (slice(a_r - br0, b_r - br0), slice(a_c - bc0, b_c - bc0)))

    def valid_at(self, cr: np.ndarray) -> np.ndarray:
        """Validity of integer level-0 pixels `cr` (..., 2) (col, row); False beyond the raster."""
        cr = np.asarray(cr, dtype=np.int64)
        flat = cr.reshape(-1, 2)
        out = np.zeros(flat.shape[0], dtype=bool)
        height, width = self.source.shape
        inside = (flat[:, 0] >= 0) & (flat[:, 0] < width) & (flat[:, 1] >= 0) & (flat[:, 1] < height)
        idx = np.flatnonzero(inside)
        if idx.size:
            keys = (flat[idx, 1] // BLOCK_PX) * (width // BLOCK_PX + 1) + flat[idx, 0] // BLOCK_PX
            order = np.argsort(keys, kind="stable")
            idx, keys = idx[order], keys[order]
            starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
            for a, b in zip(starts, np.r_[starts[1:], idx.size], strict=True):
                c, r = flat[idx[a], 0] // BLOCK_PX, flat[idx[a], 1] // BLOCK_PX
                _, valid = self.block(0, int(c), int(r))
                sel = idx[a:b]
                out[sel] = valid[flat[sel, 1] - r * BLOCK_PX, flat[sel, 0] - c * BLOCK_PX]
        return out.reshape(cr.shape[:-1])
