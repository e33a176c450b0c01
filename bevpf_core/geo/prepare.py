"""`prepare_map`: any GeoTIFF (any CRS, any size) → a north-up UTM Cloud-Optimized GeoTIFF with overviews.

The conversion streams: the output grid is cut into windows; each window's source footprint is read
(decimated from the source's overviews when the source is much finer than the output), warped with
`rasterio.warp.reproject` (colours bilinear, the validity mask nearest neighbour, as GDAL's dataset
mask: alpha, no-data or mask band) and written to a tiled temporary GeoTIFF; GDAL's COG driver then
copies it with 512 px tiles and average-resampled overviews down to one tile. Memory stays bounded by
the window size and GDAL's cache (`GDAL_CACHEMAX_MB`), whatever the map's size.

A map already on a north-up UTM grid at the asked resolution is copied window by window without
resampling. `GeoMap.open` uses the same conversion for maps it cannot read as they are (another CRS,
a rotated grid, another resolution) and caches the result (`open_utm_file`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
import rasterio.shutil
from pyproj import CRS
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import RasterioIOError
from rasterio.transform import Affine
from rasterio.warp import reproject, transform_bounds
from rasterio.windows import Window
from tqdm import tqdm

from bevpf_core.geo.geotiff import (
    GeoTiffInfo,
    MapSource,
    Resolution,
    check_resolution,
    choose_target,
    inspect_geotiff,
    open_geotiff,
    target_grid,
)
from bevpf_core.geo.raster import BLOCK_PX, GDAL_CACHEMAX_MB

__all__ = ["CACHE_DIR_NAME", "Compression", "PreparedMap", "open_utm_file", "prepare_map", "user_cache_dir"]

_log = logging.getLogger(__name__)

CACHE_DIR_NAME = ".bevpf-cache"
"""Name of the default cache folder of `GeoMap.open`'s conversions, created beside the source GeoTIFF."""

Compression = Literal["deflate", "jpeg"]
"""Tile compression of a prepared map: lossless deflate (default) or JPEG (quality 90; ~10× smaller)."""

_CACHE_FORMAT_VERSION = 2
_WINDOW_PX = 2048  # side of the output windows warped at a time
_MAX_SOURCE_PX = 4096  # longest side of one window's source read (decimated beyond)


@dataclass(frozen=True)
class PreparedMap:
    """What `prepare_map` wrote.

    Attributes:
        path: the COG.
        epsg: its UTM zone.
        res_m_per_px: its pixel side, metres.
        shape: (H, W) pixels.
        overviews: decimation factors of its overviews.
        reprojected: True when pixels were warped (another CRS, grid or resolution), False when copied.
    """

    path: Path
    epsg: int
    res_m_per_px: float
    shape: tuple[int, int]
    overviews: tuple[int, ...]
    reprojected: bool


def prepare_map(
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    res_m_per_px: Resolution = "auto",
    compress: Compression = "deflate",
    progress: bool = True,
) -> PreparedMap:
    """Convert a GeoTIFF once into a north-up UTM COG with overviews, in bounded memory.

    Args:
        source: an 8-bit RGB, RGBA, grey or grey + alpha GeoTIFF in any CRS.
        out: the COG to write (its folder is created; an existing file is replaced atomically).
        res_m_per_px: output resolution (see `bevpf_core.geo.geotiff.Resolution`).
        compress: tile compression, "deflate" (lossless) or "jpeg" (lossy, quality 90).
        progress: show a progress bar over the windows.

    Returns:
        What was written.

    Raises:
        FileNotFoundError, ValueError: an unreadable or unsupported source (the message names it), an
            output that cannot be written.
    """
    source, out = Path(source).expanduser(), Path(out).expanduser()
    res_m_per_px = check_resolution(source, res_m_per_px)
    if compress not in ("deflate", "jpeg"):
        raise ValueError(f"compress must be 'deflate' or 'jpeg', got {compress!r}")
    if out.resolve() == source.resolve():
        raise ValueError(f"map prepare: the output {out} is the source itself; choose another --out")
    with open_geotiff(source) as ds:
        info = inspect_geotiff(ds, source)
        epsg, res = choose_target(ds, info, source, res_m_per_px)
        reprojected = epsg is not None
        if reprojected:
            transform, width, height = target_grid(ds, info.crs, CRS.from_epsg(epsg), res)
        else:
            epsg, transform, width, height = info.epsg, ds.transform, ds.width, ds.height
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"map prepare: cannot create the folder of {out}: {exc}") from exc
        tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.tif")
        final_tmp = out.with_name(f".{out.stem}.cog{os.getpid()}.tif")
        try:
            _write_tiled(ds, info, tmp, epsg, transform, width, height, reprojected, progress, source)
            if progress:
                tqdm.write(f"writing {out.name}: Cloud-Optimized GeoTIFF with overviews …")
            options = {"COMPRESS": "JPEG", "QUALITY": 90} if compress == "jpeg" else {"COMPRESS": "DEFLATE", "PREDICTOR": "YES"}
            with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHEMAX_MB, GDAL_NUM_THREADS="ALL_CPUS"):
                rasterio.shutil.copy(tmp, final_tmp, driver="COG", BLOCKSIZE=BLOCK_PX, BIGTIFF="IF_SAFER",
                                     OVERVIEW_RESAMPLING="AVERAGE", NUM_THREADS="ALL_CPUS", **options)
            os.replace(final_tmp, out)
        except (OSError, RasterioIOError) as exc:
            raise ValueError(f"map prepare: could not write {out}: {exc}") from exc
        finally:
            tmp.unlink(missing_ok=True)
            final_tmp.unlink(missing_ok=True)
    with rasterio.open(out) as written:
        overviews = tuple(written.overviews(1))
    _log.info("prepared %s → %s (EPSG:%d, %.4f m/px, %d × %d px, overviews %s)", source, out, epsg,
              float(transform.a), width, height, overviews)
    return PreparedMap(path=out, epsg=int(epsg), res_m_per_px=float(transform.a), shape=(height, width),
                       overviews=overviews, reprojected=reprojected)


def _write_tiled(ds, info: GeoTiffInfo, path: Path, epsg: int, transform: Affine, width: int, height: int,
                 reprojected: bool, progress: bool, source: Path) -> None:
    """The output grid as a tiled RGBA GeoTIFF (alpha = valid), one window at a time."""
    profile = {
        "driver": "GTiff", "width": width, "height": height, "count": 4, "dtype": "uint8",
        "crs": CRS.from_epsg(int(epsg)).to_wkt(), "transform": transform, "tiled": True,
        "blockxsize": BLOCK_PX, "blockysize": BLOCK_PX, "compress": "zstd", "zstd_level": 1,
        "photometric": "RGB", "alpha": "YES", "interleave": "pixel", "BIGTIFF": "IF_SAFER",
    }
    windows = [Window(c, r, min(_WINDOW_PX, width - c), min(_WINDOW_PX, height - r))
               for r in range(0, height, _WINDOW_PX) for c in range(0, width, _WINDOW_PX)]
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHEMAX_MB), rasterio.open(path, "w", **profile) as dst:
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
        bar = tqdm(windows, desc=f"{'warping' if reprojected else 'copying'} {source.name}", unit="window",
                   disable=not progress, leave=False)
        for window in bar:
            if reprojected:
                image, valid = _warp_window(ds, info, window, transform, CRS.from_epsg(int(epsg)))
            else:
                image, valid = _read_window(ds, info, window)
            dst.write(np.moveaxis(image, -1, 0), indexes=[1, 2, 3], window=window)
            dst.write(np.where(valid, np.uint8(255), np.uint8(0)), 4, window=window)


def _read_window(ds, info: GeoTiffInfo, window: Window, out_shape: tuple[int, int] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A source window (optionally decimated to `out_shape` (h, w)) as (image (h, w, 3), valid (h, w))."""
    h, w = out_shape or (int(window.height), int(window.width))
    grey = info.bands[0] == info.bands[1] == info.bands[2]
    indexes = [info.bands[0]] if grey else list(info.bands)
    resampling = Resampling.average if out_shape else Resampling.nearest
    colour = ds.read(indexes, window=window, out_shape=(len(indexes), h, w), resampling=resampling)
    valid = ds.dataset_mask(window=window, out_shape=(h, w)) >= 128
    image = np.repeat(colour[0][:, :, None], 3, axis=2) if grey else np.ascontiguousarray(np.moveaxis(colour, 0, -1))
    image[~valid] = 0
    return image, valid


def _warp_window(ds, info: GeoTiffInfo, window: Window, transform: Affine, dst_crs: CRS
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One output window warped from the source pixels under it (bilinear colours, nearest mask)."""
    h, w = int(window.height), int(window.width)
    dst_transform = transform @ Affine.translation(window.col_off, window.row_off)
    left, top = dst_transform @ (0, 0)
    right, bottom = dst_transform @ (w, h)
    image = np.zeros((h, w, 3), dtype=np.uint8)
    valid = np.zeros((h, w), dtype=bool)
    try:
        src_bounds = transform_bounds(dst_crs, info.crs, left, bottom, right, top, densify_pts=21)
    except Exception:  # noqa: BLE001 — a window beyond the source CRS's domain has no source pixels
        return image, valid
    if not all(math.isfinite(v) for v in src_bounds):
        return image, valid
    x0, y0, x1, y1 = src_bounds
    inverse = ~ds.transform  # any source grid: rotated, south-up, non-square
    cr = np.array([inverse @ (x, y) for x in (x0, x1) for y in (y0, y1)])  # (4, 2)
    col0, row0 = (math.floor(v) - 2 for v in cr.min(axis=0))  # bilinear needs a margin
    col1, row1 = (math.ceil(v) + 2 for v in cr.max(axis=0))
    col0, row0, col1, row1 = max(col0, 0), max(row0, 0), min(col1, ds.width), min(row1, ds.height)
    if col0 >= col1 or row0 >= row1:
        return image, valid
    src_window = Window(col0, row0, col1 - col0, row1 - row0)
    # Much finer source than output: read it decimated (from its overviews) to about twice the output's
    # pixel density, bounded by _MAX_SOURCE_PX.
    factor = max(1.0, src_window.width / (2 * w), src_window.height / (2 * h),
                 max(src_window.width, src_window.height) / _MAX_SOURCE_PX)
    out_shape = None
    if factor > 1.0:
        out_shape = (max(1, math.ceil(src_window.height / factor)), max(1, math.ceil(src_window.width / factor)))
    src_image, src_valid = _read_window(ds, info, src_window, out_shape)
    src_transform = ds.transform @ Affine.translation(col0, row0) @ Affine.scale(
        src_window.width / src_image.shape[1], src_window.height / src_image.shape[0])
    colour = np.zeros((3, h, w), dtype=np.uint8)
    reproject(source=np.moveaxis(src_image, -1, 0), destination=colour, src_transform=src_transform,
              src_crs=info.crs, dst_transform=dst_transform, dst_crs=dst_crs, resampling=Resampling.bilinear)
    mask = np.zeros((h, w), dtype=np.uint8)
    reproject(source=np.where(src_valid, np.uint8(255), np.uint8(0)), destination=mask,
              src_transform=src_transform, src_crs=info.crs, dst_transform=dst_transform, dst_crs=dst_crs,
              dst_nodata=0, resampling=Resampling.nearest)
    valid = mask >= 128
    image = np.ascontiguousarray(np.moveaxis(colour, 0, -1))
    image[~valid] = 0
    return image, valid


# --------------------------------------------------------------------------------- GeoMap.open's cache


def open_utm_file(
    path: str | os.PathLike, *, res_m_per_px: Resolution = "auto", cache_dir: str | os.PathLike | None = None
) -> tuple[Path, MapSource]:
    """The file `GeoMap.open` reads for `path`: the file itself, or its cached prepared conversion.

    A map on a north-up square-pixel UTM grid at the asked resolution is read as it is. Anything else
    — another CRS, a rotated or south-up grid, another resolution — is converted once with
    `prepare_map` into a cache folder, keyed by the source's path, size and mtime, the target zone and
    resolution; later calls with the same key reuse it.

    Args:
        path: the GeoTIFF.
        res_m_per_px: see `bevpf_core.geo.geotiff.Resolution`.
        cache_dir: where conversions are cached. None: a `.bevpf-cache` folder beside the input, or,
            when that cannot be written, `user_cache_dir()`. An explicit folder must be writable.

    Returns:
        (the file to read, where its pixels came from).
    """
    path = Path(path).expanduser()
    res_m_per_px = check_resolution(path, res_m_per_px)
    with open_geotiff(path) as ds:
        info = inspect_geotiff(ds, path)
        epsg, res = choose_target(ds, info, path, res_m_per_px)
    if epsg is None:
        return path, MapSource(path=path, crs=info.crs_name)
    name = _cache_name(path, epsg, res)
    folders = _cache_folders(path, cache_dir)
    for folder in folders:  # any existing entry, even in a folder we could not write
        cached = folder / name
        if cached.is_file() and _readable_utm(cached):
            return cached, MapSource(path=path, crs=info.crs_name, reprojected=True, cache_path=cached,
                                     from_cache=True)
    folder = _writable_folder(path, folders, explicit=cache_dir is not None)
    prepared = prepare_map(path, folder / name, res_m_per_px=res, progress=_log.isEnabledFor(logging.INFO))
    _log.info("reprojected %s (%s) to EPSG:%d at %.4f m/px, cached at %s", path, info.crs_name, epsg,
              prepared.res_m_per_px, prepared.path)
    return prepared.path, MapSource(path=path, crs=info.crs_name, reprojected=True, cache_path=prepared.path)


def user_cache_dir() -> Path:
    """The per-user fallback cache of converted maps: `$XDG_CACHE_HOME/bevpf/maps` (default `~/.cache`)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "bevpf" / "maps"


def _cache_name(path: Path, epsg: int, res_m_per_px: float | None) -> str:
    """File name of a cached conversion: the source stem, target, and a hash of the source identity."""
    stat = path.stat()
    key = json.dumps(
        {
            "version": _CACHE_FORMAT_VERSION,
            "path": str(path.resolve()),
            "size": stat.st_size,
            "mtime_ns": stat.st_mtime_ns,
            "epsg": epsg,
            "res_m_per_px": "native" if res_m_per_px is None else repr(float(res_m_per_px)),
            "resampling": "bilinear+nearest-mask",
        },
        sort_keys=True,
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    res_tag = "native" if res_m_per_px is None else f"{res_m_per_px:.4g}m"
    return f"{path.stem}.utm{epsg}.{res_tag}.{digest}.tif"


def _cache_folders(path: Path, cache_dir: str | os.PathLike | None) -> list[Path]:
    """Cache folders in order of preference: the explicit one, else beside the input then the user's."""
    if cache_dir is not None:
        return [Path(cache_dir).expanduser()]
    return [path.parent / CACHE_DIR_NAME, user_cache_dir()]


def _writable_folder(path: Path, folders: list[Path], explicit: bool) -> Path:
    """The first folder that can be created and written; a ValueError when there is none."""
    for folder in folders:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if os.access(folder, os.W_OK | os.X_OK):
                return folder
        except OSError:
            pass
        if explicit:
            raise ValueError(f"cache_dir {folder} (for {path}) cannot be created or written")
        _log.warning("cannot write the map cache folder %s; trying the next one", folder)
    raise ValueError(
        f"{path} must be converted to a UTM grid, but no cache folder can be written ({', '.join(map(str, folders))}); "
        f"convert it once with `bevpf map prepare {path} --out MAP.tif` and open MAP.tif"
    )


def _readable_utm(path: Path) -> bool:
    """True when `path` opens as a north-up UTM GeoTIFF (else it is logged and converted again)."""
    try:
        with open_geotiff(path) as ds:
            info = inspect_geotiff(ds, path)
        if info.epsg is None or not info.north_up_square:
            raise ValueError("not a north-up UTM raster")
    except (RasterioIOError, ValueError) as exc:
        _log.warning("ignoring the unreadable map cache file %s (%s); converting again", path, exc)
        return False
    return True
