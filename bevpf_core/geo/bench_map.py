"""Large test orthophotos made cheaply: procedural texture written window by window into a UTM COG.

`write_bench_map` makes a square map of a given area (e.g. 100 km² at 0.3 m/px: 33 333² px, 3.3 GB of
RGB) in bounded memory, for `bevpf bench --map-km2`: a smooth field of land-cover colours (cubic
interpolation of a coarse random grid, one cell per 64 px, so windows join without seams) with fine
per-window grain. It only has to look like an orthophoto to the map reader and the console — its
pixels are not meant to localise on.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import rasterio
import rasterio.shutil
from pyproj import CRS
from rasterio.enums import ColorInterp
from rasterio.transform import Affine
from rasterio.windows import Window
from tqdm import tqdm

from bevpf_core.geo.raster import BLOCK_PX, GDAL_CACHEMAX_MB

__all__ = ["BENCH_MAP_EPSG", "bench_map_side_px", "write_bench_map"]

BENCH_MAP_EPSG = 32617
"""UTM zone 17N: where bench maps lie by default."""

_CENTRE_UTM = (450_000.0, 4_450_000.0)
_CELL_PX = 64
_MARGIN = 2  # coarse cells around a window (cubic interpolation reaches 2 cells)
_WINDOW_PX = 2048
_PALETTE = np.array([[92, 110, 60], [128, 120, 80], [60, 82, 46], [150, 140, 110], [110, 100, 70]], np.float32)
_LUT = np.stack([np.interp(np.arange(256) / 255 * (len(_PALETTE) - 1), np.arange(len(_PALETTE)), _PALETTE[:, k])
                 for k in range(3)], axis=-1).astype(np.uint8)[:, None, :]  # (256, 1, 3): cover → RGB


def bench_map_side_px(area_km2: float, res_m_per_px: float) -> int:
    """Side in pixels of the square bench map of `area_km2` at `res_m_per_px`."""
    if not (math.isfinite(area_km2) and area_km2 > 0):
        raise ValueError(f"bench map area must be a positive number of km², got {area_km2!r}")
    return max(1, round(math.sqrt(area_km2) * 1000.0 / res_m_per_px))


def write_bench_map(
    path: str | os.PathLike,
    area_km2: float,
    *,
    res_m_per_px: float = 0.3,
    centre_utm: tuple[float, float] = _CENTRE_UTM,
    epsg: int = BENCH_MAP_EPSG,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Write a square procedural orthophoto of `area_km2` as a JPEG-compressed UTM COG with overviews.

    Args:
        path: the COG to write (replaced atomically).
        area_km2: its area.
        res_m_per_px: its pixel side.
        centre_utm: UTM (easting, northing) of its centre (e.g. a recording's area, to replay it there).
        epsg: its UTM zone.
        seed: the texture's seed (same seed and size: same pixels).
        progress: show a progress bar.

    Returns:
        `path`.
    """
    path = Path(path)
    side = bench_map_side_px(area_km2, res_m_per_px)
    half = side * res_m_per_px / 2
    west, north = round((centre_utm[0] - half) / res_m_per_px) * res_m_per_px, round((centre_utm[1] + half) / res_m_per_px) * res_m_per_px
    cells = side // _CELL_PX + 2 * _MARGIN + 2
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (cells, cells, 2), dtype=np.uint8)  # (land cover, brightness) per cell
    coarse[..., 1] = 120 + coarse[..., 1] // 3  # brightness 120-205 (×1/160 below)
    grain = rng.integers(0, 24, (_WINDOW_PX + 256, _WINDOW_PX + 256, 3), dtype=np.uint8)  # reused, shifted
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.tif")
    final_tmp = path.with_name(f".{path.stem}.cog{os.getpid()}.tif")
    profile = {
        "driver": "GTiff", "width": side, "height": side, "count": 3, "dtype": "uint8",
        "crs": CRS.from_epsg(int(epsg)).to_wkt(),
        "transform": Affine(res_m_per_px, 0.0, west, 0.0, -res_m_per_px, north),
        "tiled": True, "blockxsize": BLOCK_PX, "blockysize": BLOCK_PX, "compress": "zstd", "zstd_level": 1,
        "photometric": "RGB", "interleave": "pixel", "BIGTIFF": "IF_SAFER",
    }
    windows = [(c, r) for r in range(0, side, _WINDOW_PX) for c in range(0, side, _WINDOW_PX)]
    try:
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHEMAX_MB), rasterio.open(tmp, "w", **profile) as dst:
            dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
            for c0, r0 in tqdm(windows, desc=f"texture {area_km2:g} km²", unit="window", disable=not progress, leave=False):
                w, h = min(_WINDOW_PX, side - c0), min(_WINDOW_PX, side - r0)
                image = _texture(coarse, grain, c0, r0, w, h, np.random.default_rng((seed, r0, c0)))
                dst.write(np.moveaxis(image, -1, 0), window=Window(c0, r0, w, h))
        if progress:
            tqdm.write(f"writing {path.name}: Cloud-Optimized GeoTIFF with overviews …")
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHEMAX_MB, GDAL_NUM_THREADS="ALL_CPUS"):
            rasterio.shutil.copy(tmp, final_tmp, driver="COG", BLOCKSIZE=BLOCK_PX, COMPRESS="JPEG", QUALITY=85,
                                 BIGTIFF="IF_SAFER", OVERVIEW_RESAMPLING="AVERAGE", NUM_THREADS="ALL_CPUS")
        os.replace(final_tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        final_tmp.unlink(missing_ok=True)
    return path


def _texture(coarse: np.ndarray, grain: np.ndarray, c0: int, r0: int, w: int, h: int,
             rng: np.random.Generator) -> np.ndarray:
    """(h, w, 3) uint8 pixels of the window at map pixel (c0, r0)."""
    gc0, gr0 = c0 // _CELL_PX, r0 // _CELL_PX
    gc1, gr1 = (c0 + w) // _CELL_PX + 2 * _MARGIN + 1, (r0 + h) // _CELL_PX + 2 * _MARGIN + 1
    sub = coarse[gr0:gr1, gc0:gc1]
    up = cv2.resize(sub, ((gc1 - gc0) * _CELL_PX, (gr1 - gr0) * _CELL_PX), interpolation=cv2.INTER_CUBIC)
    top, left = r0 - gr0 * _CELL_PX + _MARGIN * _CELL_PX, c0 - gc0 * _CELL_PX + _MARGIN * _CELL_PX
    cover, light = cv2.split(up[top : top + h, left : left + w])  # uint8 (h, w) each
    colour = cv2.LUT(cv2.merge([cover, cover, cover]), _LUT)  # land-cover colour
    colour = cv2.multiply(colour, cv2.merge([light, light, light]), scale=1.0 / 160.0)  # brightness
    dy, dx = rng.integers(0, grain.shape[0] - h + 1), rng.integers(0, grain.shape[1] - w + 1)
    return cv2.add(colour, grain[dy : dy + h, dx : dx + w], dtype=cv2.CV_8U)
