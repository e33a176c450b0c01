"""GeoTIFF orthophotos ↔ north-up UTM rasters: reading, one-time cached reprojection, writing.

`load_utm_raster` turns any geo-referenced 8-bit GeoTIFF (RGB, RGBA, grey, grey + alpha; any CRS) into
a north-up raster with square pixels in a WGS 84 UTM zone, plus a validity mask; `GeoMap.open` wraps it.
`save_geotiff` writes such a raster (the synthetic world generator writes its orthophotos with it, and
the reprojection cache is made of its files).

Convention: a raster is `image (H, W, 3) uint8` + `valid (H, W) bool`, row 0 north, columns east; the
north-west corner of pixel (0, 0) is at UTM (`west_utm`, `north_utm`), pixels are `res_m_per_px` square.
`image` is 0 wherever `valid` is False.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
from pyproj import CRS, Transformer
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import RasterioIOError
from rasterio.transform import Affine
from rasterio.warp import calculate_default_transform, reproject, transform_bounds

from bevpf_core.geo.utm import is_utm_epsg, utm_epsg_for

__all__ = [
    "CACHE_DIR_NAME",
    "DEFAULT_REPROJECT_RES_M_PER_PX",
    "MapSource",
    "Resolution",
    "UtmRaster",
    "load_utm_raster",
    "save_geotiff",
    "user_cache_dir",
]

_log = logging.getLogger(__name__)

DEFAULT_REPROJECT_RES_M_PER_PX = 0.3
"""Resolution a non-UTM map is reprojected to when none is asked for (the paper's 0.3 m/px)."""

CACHE_DIR_NAME = ".bevpf-cache"
"""Name of the default cache folder, created beside the source GeoTIFF."""

Resolution = float | None | Literal["auto"]
"""How `load_utm_raster` / `GeoMap.open` choose the output resolution (m/px):

- ``"auto"``: a map already in a WGS 84 UTM zone keeps its native resolution (and is not resampled at
  all when its pixels are square and north-up); any other map is reprojected at
  `DEFAULT_REPROJECT_RES_M_PER_PX` (0.3 m/px).
- ``None``: the native metric resolution, for every map: UTM maps keep theirs; others are reprojected at
  GDAL's suggested resolution (`calculate_default_transform`: square pixels, the source's pixel count
  kept along the diagonal), i.e. the true ground size of the source pixels.
- a float: exactly that resolution; a UTM map whose resolution differs (relative 1e-6) is resampled.
"""

_CACHE_FORMAT_VERSION = 1
_RES_REL_TOL = 1e-6
_TILE_PX = 256


@dataclass(frozen=True)
class MapSource:
    """Where a map's pixels came from.

    Attributes:
        path: the GeoTIFF it was opened from.
        crs: the source's CRS as a short string (`EPSG:3395`, or its name when it has no EPSG code).
        reprojected: True when the pixels were warped at load (another CRS, grid or resolution), False
            when read as they are in the file.
        cache_path: the cached reprojection read or written; None when not reprojected or when no cache
            file could be written.
        from_cache: True when the pixels were read from an existing cache file.
    """

    path: Path
    crs: str
    reprojected: bool = False
    cache_path: Path | None = None
    from_cache: bool = False


@dataclass(frozen=True)
class UtmRaster:
    """A north-up, square-pixel raster in a WGS 84 UTM zone, as loaded from a GeoTIFF.

    Attributes:
        image: (H, W, 3) uint8 RGB, 0 where `valid` is False.
        valid: (H, W) bool, False where the source had alpha 0 / no-data or no coverage (padding).
        epsg: the UTM zone's EPSG code (326zz north, 327zz south).
        west_utm: easting of the west edge (the NW corner of pixel (0, 0)), metres.
        north_utm: northing of the north edge, metres.
        res_m_per_px: pixel side, metres.
        source: where the pixels came from.
    """

    image: np.ndarray
    valid: np.ndarray
    epsg: int
    west_utm: float
    north_utm: float
    res_m_per_px: float
    source: MapSource


# --------------------------------------------------------------------------------------------- writing


def save_geotiff(
    path: str | os.PathLike,
    image: np.ndarray,
    valid: np.ndarray | None,
    epsg: int,
    west_utm: float,
    north_utm: float,
    res_m_per_px: float,
) -> Path:
    """Write a north-up UTM orthophoto as a tiled, deflate-compressed RGB(A) GeoTIFF.

    Args:
        path: output file (its folder must exist); overwritten if present.
        image: (H, W, 3) uint8 RGB, row 0 north.
        valid: (H, W) bool validity mask, written as an alpha band (255 valid, 0 invalid); None: RGB only.
        epsg: WGS 84 UTM zone (326zz / 327zz).
        west_utm, north_utm: UTM easting / northing (m) of the NW corner of pixel (0, 0).
        res_m_per_px: square pixel side in metres.

    Returns:
        The path written.
    """
    path = Path(path)
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"save_geotiff({path}): image must be (H, W, 3) uint8, got {image.shape} {image.dtype}"
        )
    height, width = image.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"save_geotiff({path}): image is empty ({image.shape})")
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != (height, width) or valid.dtype != np.bool_:
            raise ValueError(
                f"save_geotiff({path}): valid must be ({height}, {width}) bool, "
                f"got {valid.shape} {valid.dtype}"
            )
    if not is_utm_epsg(int(epsg)):
        raise ValueError(f"save_geotiff({path}): EPSG:{epsg} is not a WGS 84 UTM zone (326zz / 327zz)")
    if not (np.isfinite(res_m_per_px) and res_m_per_px > 0):
        raise ValueError(f"save_geotiff({path}): res_m_per_px must be positive, got {res_m_per_px}")
    if not (np.isfinite(west_utm) and np.isfinite(north_utm)):
        raise ValueError(f"save_geotiff({path}): the origin ({west_utm}, {north_utm}) is not finite")

    count = 3 if valid is None else 4
    res = float(res_m_per_px)
    profile = {
        "driver": "GTiff",
        "width": width,
        "height": height,
        "count": count,
        "dtype": "uint8",
        "crs": CRS.from_epsg(int(epsg)).to_wkt(),
        "transform": Affine(res, 0.0, float(west_utm), 0.0, -res, float(north_utm)),
        "tiled": True,
        "blockxsize": _TILE_PX,
        "blockysize": _TILE_PX,
        "compress": "deflate",
        "predictor": 2,
        "photometric": "RGB",
        "interleave": "pixel",
    }
    if valid is not None:
        profile["alpha"] = "YES"  # unassociated (non-premultiplied) alpha
    bands = np.moveaxis(image, -1, 0)  # (3, H, W): rasterio's band-first layout
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(bands, indexes=[1, 2, 3])
        if valid is not None:
            dst.write(np.where(valid, np.uint8(255), np.uint8(0)), 4)
            dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
        else:
            dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
    return path


# --------------------------------------------------------------------------------------------- reading


def load_utm_raster(
    path: str | os.PathLike,
    *,
    res_m_per_px: Resolution = "auto",
    cache_dir: str | os.PathLike | None = None,
) -> UtmRaster:
    """Read a GeoTIFF as a north-up UTM raster, reprojecting (once, cached) where it needs to be.

    A map in a WGS 84 UTM zone with square north-up pixels is read as is (unless a different
    resolution is asked for). Anything else — another CRS, non-square pixels, a rotated or south-up
    geotransform — is warped to a UTM grid: the source's own zone when it is UTM, else the zone of the
    raster's centre. Colours are resampled bilinearly, the validity mask with nearest neighbour, so
    pixels outside the source footprint are invalid. The output grid is aligned to multiples of the
    resolution. The warped raster is cached as a GeoTIFF keyed by the source's path, size and mtime, the
    target zone and resolution; a later call with the same key reads the cache instead of warping.

    Args:
        path: the GeoTIFF: 8-bit RGB, RGBA (alpha < 128 → invalid), grey or grey + alpha (grey
            replicated to RGB); pixels whose bands all equal the no-data value, and pixels masked by an
            internal or `.msk` mask, are invalid too (GDAL's dataset mask).
        res_m_per_px: output resolution, see `Resolution` ("auto", None = native metric, or metres).
        cache_dir: where reprojected maps are cached. None: a `.bevpf-cache` folder beside the input,
            or, when that cannot be written, `user_cache_dir()`. An explicit folder must be writable.

    Returns:
        The raster (see `UtmRaster`).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable raster, has no CRS or geotransform, is not 8-bit, or its
            bands are neither RGB(A) nor grey(+alpha); every message names the file.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"map GeoTIFF {path} does not exist")
    if not path.is_file():
        raise ValueError(f"map GeoTIFF {path} is not a file")
    if res_m_per_px is not None and not (isinstance(res_m_per_px, str) and res_m_per_px == "auto"):
        try:
            res = float(res_m_per_px)
        except (TypeError, ValueError):
            res = float("nan")
        if not (np.isfinite(res) and res > 0):
            raise ValueError(f"{path}: res_m_per_px must be positive, None or 'auto', got {res_m_per_px!r}")
        res_m_per_px = res
    try:
        dataset = rasterio.open(path)
    except RasterioIOError as exc:
        raise ValueError(f"{path} is not a readable raster (GDAL: {exc})") from exc
    with dataset as ds:
        src = _inspect(ds, path)
        target_epsg, target_res = _choose_target(ds, src, path, res_m_per_px)
        if target_epsg is None:
            image, valid = _read_direct(ds, src)
            transform = ds.transform
            return UtmRaster(
                image=image,
                valid=valid,
                epsg=src.epsg,
                west_utm=float(transform.c),
                north_utm=float(transform.f),
                res_m_per_px=float(transform.a),
                source=MapSource(path=path, crs=src.crs_name),
            )
        name = _cache_name(path, target_epsg, target_res)
        folders = _cache_folders(path, cache_dir)
        for folder in folders:  # read any existing entry, even from a folder we could not write
            if (folder / name).is_file():
                cached = _read_cache(folder / name, path, src.crs_name)
                if cached is not None:
                    return cached
        cache_file = _writable_cache_file(path, name, folders, explicit=cache_dir is not None)
        image, valid, transform = _warp(ds, src, target_epsg, target_res)

    west, north, res = float(transform.c), float(transform.f), float(transform.a)
    written = _write_cache(cache_file, image, valid, target_epsg, west, north, res) if cache_file else None
    _log.info("reprojected %s (%s) to EPSG:%d at %.4f m/px%s", path, src.crs_name, target_epsg, res,
              f", cached at {written}" if written else "")
    return UtmRaster(
        image=image,
        valid=valid,
        epsg=target_epsg,
        west_utm=west,
        north_utm=north,
        res_m_per_px=res,
        source=MapSource(path=path, crs=src.crs_name, reprojected=True, cache_path=written),
    )


def user_cache_dir() -> Path:
    """The per-user fallback cache of reprojected maps: `$XDG_CACHE_HOME/bevpf/maps` (default `~/.cache`)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "bevpf" / "maps"


@dataclass(frozen=True)
class _Source:
    bands: tuple[int, int, int]  # 1-based band indexes read as R, G, B ((1, 1, 1) for grey)
    crs: CRS
    crs_name: str
    epsg: int | None  # set only when the CRS is a WGS 84 UTM zone
    north_up_square: bool


def _inspect(ds: rasterio.DatasetReader, path: Path) -> _Source:
    if ds.crs is None:
        if ds.gcps[0]:
            raise ValueError(
                f"{path} is geo-referenced by ground control points only, with no CRS on its grid; "
                f"warp it to a projected CRS first (e.g. `gdalwarp -t_srs EPSG:326zz {path} out.tif`)"
            )
        raise ValueError(
            f"{path} has no CRS (coordinate reference system), so its pixels cannot be placed on the "
            f"Earth; set its EPSG code, e.g. `gdal_edit.py -a_srs EPSG:32619 {path}` or with rasterio "
            f"(`with rasterio.open(path, 'r+') as ds: ds.crs = 'EPSG:32619'`)"
        )
    if ds.transform.is_identity:
        raise ValueError(
            f"{path} has a CRS ({ds.crs}) but no geotransform (pixel → map coordinates); set it, e.g. "
            f"`gdal_edit.py -a_ullr <west> <north> <east> <south> {path}`"
        )
    if any(dtype != "uint8" for dtype in ds.dtypes):
        raise ValueError(
            f"{path} has bands of type {sorted(set(ds.dtypes))}; only 8-bit (uint8) orthophotos are "
            f"supported; convert it, e.g. `gdal_translate -ot Byte -scale {path} out.tif`"
        )
    interp = list(ds.colorinterp)
    if ColorInterp.palette in interp:
        raise ValueError(
            f"{path} is a paletted image; expand it to RGB first: `gdal_translate -expand rgb {path} out.tif`"
        )
    rgb = (ColorInterp.red, ColorInterp.green, ColorInterp.blue)
    colour = [i + 1 for i, ci in enumerate(interp) if ci != ColorInterp.alpha]  # 1-based band indexes
    if all(ci in interp for ci in rgb):
        bands = tuple(interp.index(ci) + 1 for ci in rgb)
    elif len(colour) >= 3:  # e.g. three "undefined" bands: read them in file order as R, G, B
        bands = (colour[0], colour[1], colour[2])
    elif len(colour) == 1 and interp[colour[0] - 1] in (ColorInterp.gray, ColorInterp.undefined):
        bands = (colour[0],) * 3
    else:
        raise ValueError(
            f"{path} has {ds.count} band(s) ({', '.join(ci.name for ci in interp)}); expected RGB, RGBA, "
            f"grey or grey + alpha"
        )
    crs = CRS.from_wkt(ds.crs.to_wkt())
    epsg = crs.to_epsg()
    t = ds.transform
    north_up_square = (
        t.b == 0.0 and t.d == 0.0 and t.a > 0 and t.e < 0 and abs(t.a + t.e) <= _RES_REL_TOL * t.a
    )
    return _Source(
        bands=bands,
        crs=crs,
        crs_name=f"EPSG:{epsg}" if epsg is not None else crs.name,
        epsg=epsg if is_utm_epsg(epsg) else None,
        north_up_square=north_up_square,
    )


def _choose_target(
    ds: rasterio.DatasetReader, src: _Source, path: Path, res_m_per_px: Resolution
) -> tuple[int | None, float | None]:
    """(target EPSG, target resolution or None for native); EPSG None: read as is."""
    if src.epsg is not None:
        if src.north_up_square and (
            res_m_per_px in ("auto", None)
            or abs(float(res_m_per_px) - ds.transform.a) <= _RES_REL_TOL * float(res_m_per_px)
        ):
            return None, None
        return src.epsg, None if res_m_per_px in ("auto", None) else float(res_m_per_px)
    centre_x, centre_y = ds.transform @ (ds.width / 2.0, ds.height / 2.0)
    to_lonlat = Transformer.from_crs(src.crs, CRS.from_epsg(4326), always_xy=True)
    lon, lat = to_lonlat.transform(centre_x, centre_y)
    if not (np.isfinite(lat) and np.isfinite(lon)):
        raise ValueError(
            f"{path}: the raster centre ({centre_x}, {centre_y}) in {src.crs_name} has no lat/lon"
        )
    try:
        epsg = utm_epsg_for(float(lat), float(lon))
    except ValueError as exc:
        raise ValueError(f"{path}: no UTM zone for the raster centre: {exc}") from exc
    if res_m_per_px == "auto":
        return epsg, DEFAULT_REPROJECT_RES_M_PER_PX
    return epsg, None if res_m_per_px is None else float(res_m_per_px)


def _read_direct(ds: rasterio.DatasetReader, src: _Source) -> tuple[np.ndarray, np.ndarray]:
    valid = ds.dataset_mask() >= 128  # GDAL's mask: alpha values, or 0 / 255 from no-data or a mask band
    if src.bands[0] == src.bands[1] == src.bands[2]:
        grey = ds.read(src.bands[0])
        image = np.repeat(grey[:, :, None], 3, axis=2)  # (H, W) → (H, W, 3)
    else:
        image = np.ascontiguousarray(np.moveaxis(ds.read(list(src.bands)), 0, -1))  # (3, H, W) → (H, W, 3)
    image[~valid] = 0
    return image, valid


def _target_grid(
    ds: rasterio.DatasetReader, src_crs: CRS, dst_crs: CRS, res_m_per_px: float | None
) -> tuple[Affine, int, int]:
    """The north-up output grid: the source footprint's UTM envelope snapped out to multiples of the res."""
    if res_m_per_px is None:
        with warnings.catch_warnings():  # rasterio 1.4 itself still uses affine's deprecated `*`
            warnings.filterwarnings("ignore", message="Use `@` matmul", category=PendingDeprecationWarning)
            suggested, _, _ = calculate_default_transform(src_crs, dst_crs, ds.width, ds.height, *ds.bounds)
        res_m_per_px = float(suggested.a)
    w, h = ds.width, ds.height
    corners = np.array([ds.transform @ (c, r) for c, r in ((0, 0), (w, 0), (0, h), (w, h))])  # (4, 2)
    # Densified edges: a straight edge in the source CRS is a curve in UTM.
    left, bottom, right, top = transform_bounds(
        src_crs, dst_crs, *corners.min(axis=0), *corners.max(axis=0), densify_pts=51
    )
    res = res_m_per_px
    west, east = np.floor(left / res) * res, np.ceil(right / res) * res
    south, north = np.floor(bottom / res) * res, np.ceil(top / res) * res
    width, height = max(int(round((east - west) / res)), 1), max(int(round((north - south) / res)), 1)
    return Affine(res, 0.0, float(west), 0.0, -res, float(north)), width, height


def _warp(
    ds: rasterio.DatasetReader, src: _Source, epsg: int, res_m_per_px: float | None
) -> tuple[np.ndarray, np.ndarray, rasterio.Affine]:
    dst_crs = CRS.from_epsg(epsg)
    transform, width, height = _target_grid(ds, src.crs, dst_crs, res_m_per_px)
    grey = src.bands[0] == src.bands[1] == src.bands[2]
    read_bands = [src.bands[0]] if grey else list(src.bands)
    threads = max(1, min(4, os.cpu_count() or 1))
    colour = np.zeros((len(read_bands), height, width), dtype=np.uint8)
    reproject(
        source=ds.read(read_bands),
        destination=colour,
        src_transform=ds.transform,
        src_crs=src.crs,
        dst_transform=transform,
        dst_crs=dst_crs,
        resampling=Resampling.bilinear,
        num_threads=threads,
    )
    mask = np.zeros((height, width), dtype=np.uint8)
    reproject(
        source=ds.dataset_mask(),
        destination=mask,
        src_transform=ds.transform,
        src_crs=src.crs,
        dst_transform=transform,
        dst_crs=dst_crs,
        dst_nodata=0,
        resampling=Resampling.nearest,
        num_threads=threads,
    )
    valid = mask >= 128
    if grey:
        image = np.repeat(colour[0][:, :, None], 3, axis=2)  # (H, W) → (H, W, 3)
    else:
        image = np.ascontiguousarray(np.moveaxis(colour, 0, -1))  # (3, H, W) → (H, W, 3)
    image[~valid] = 0
    return image, valid, transform


# ----------------------------------------------------------------------------------------------- cache


def _cache_name(path: Path, epsg: int, res_m_per_px: float | None) -> str:
    """File name of the cached reprojection: the source stem, target, and a hash of the source identity."""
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


def _cache_folders(path: Path, cache_dir) -> list[Path]:
    """Cache folders in order of preference: the explicit one, else beside the input then the user's."""
    if cache_dir is not None:
        return [Path(cache_dir).expanduser()]
    return [path.parent / CACHE_DIR_NAME, user_cache_dir()]


def _writable_cache_file(path: Path, name: str, folders: list[Path], explicit: bool) -> Path | None:
    """`name` in the first folder that can be created and written; None (logged) when there is none."""
    for folder in folders:
        if _writable_dir(folder):
            return folder / name
        if explicit:
            raise ValueError(f"cache_dir {folder} (for {path}) cannot be created or written")
        _log.warning("cannot write the map cache folder %s; trying the next one", folder)
    _log.warning("no writable cache folder for %s: its reprojection will not be cached", path)
    return None


def _writable_dir(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK)


def _read_cache(cache_file: Path, source_path: Path, source_crs: str) -> UtmRaster | None:
    try:
        with rasterio.open(cache_file) as ds:
            src = _inspect(ds, cache_file)
            if src.epsg is None or not src.north_up_square:
                raise ValueError("not a north-up UTM raster")
            image, valid = _read_direct(ds, src)
            t = ds.transform
    except (RasterioIOError, ValueError) as exc:
        _log.warning("ignoring the unreadable map cache file %s (%s); reprojecting again", cache_file, exc)
        return None
    return UtmRaster(
        image=image,
        valid=valid,
        epsg=src.epsg,
        west_utm=float(t.c),
        north_utm=float(t.f),
        res_m_per_px=float(t.a),
        source=MapSource(
            path=source_path, crs=source_crs, reprojected=True, cache_path=cache_file, from_cache=True
        ),
    )


def _write_cache(
    cache_file: Path, image: np.ndarray, valid: np.ndarray, epsg: int, west: float, north: float, res: float
) -> Path | None:
    tmp = cache_file.with_name(f"{cache_file.stem}.tmp{os.getpid()}.tif")
    try:
        save_geotiff(tmp, image, valid, epsg, west, north, res)
        os.replace(tmp, cache_file)  # atomic: a concurrent reader never sees a half-written cache file
    except (OSError, RasterioIOError) as exc:
        _log.warning("could not write the map cache file %s: %s", cache_file, exc)
        tmp.unlink(missing_ok=True)
        return None
    return cache_file
