"""GeoTIFF orthophotos: checking what a file holds, choosing its UTM grid, and writing small rasters.

`inspect_geotiff` checks an 8-bit GeoTIFF (RGB, RGBA, grey, grey + alpha; any CRS) and tells which bands
are colours and whether its grid is already north-up UTM; `choose_target` and `target_grid` pick the
UTM grid a map is converted to (`bevpf_core.geo.prepare`); `save_geotiff` writes an in-memory raster
(the synthetic world generator writes its orthophotos with it). Pixels are read by windows in
`bevpf_core.geo.raster`.

Convention: a raster is `image (H, W, 3) uint8` + `valid (H, W) bool`, row 0 north, columns east; the
north-west corner of pixel (0, 0) is at UTM (`west_utm`, `north_utm`), pixels are `res_m_per_px` square.
`image` is 0 wherever `valid` is False.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
from pyproj import CRS, Transformer
from rasterio.enums import ColorInterp
from rasterio.errors import RasterioIOError
from rasterio.transform import Affine
from rasterio.warp import calculate_default_transform, transform_bounds

from bevpf_core.geo.utm import is_utm_epsg, utm_epsg_for

__all__ = [
    "DEFAULT_REPROJECT_RES_M_PER_PX",
    "GeoTiffInfo",
    "MapSource",
    "Resolution",
    "check_raster",
    "check_resolution",
    "choose_target",
    "inspect_geotiff",
    "open_geotiff",
    "save_geotiff",
    "target_grid",
]

DEFAULT_REPROJECT_RES_M_PER_PX = 0.3
"""Resolution a non-UTM map is reprojected to when none is asked for (the paper's 0.3 m/px)."""


Resolution = float | None | Literal["auto"]
"""How `GeoMap.open` / `prepare_map` choose the output resolution (m/px):

- ``"auto"``: a map already in a WGS 84 UTM zone keeps its native resolution (and is not resampled at
  all when its pixels are square and north-up); any other map is reprojected at
  `DEFAULT_REPROJECT_RES_M_PER_PX` (0.3 m/px).
- ``None``: the native metric resolution, for every map: UTM maps keep theirs; others are reprojected at
  GDAL's suggested resolution (`calculate_default_transform`: square pixels, the source's pixel count
  kept along the diagonal), i.e. the true ground size of the source pixels.
- a float: exactly that resolution; a UTM map whose resolution differs (relative 1e-6) is resampled.
"""

_RES_REL_TOL = 1e-6
_TILE_PX = 256


@dataclass(frozen=True)
class MapSource:
    """Where a map's pixels came from.

    Attributes:
        path: the GeoTIFF it was opened from.
        crs: the source's CRS as a short string (`EPSG:3395`, or its name when it has no EPSG code).
        reprojected: True when the pixels were warped (another CRS, grid or resolution) into a cached
            conversion, False when read as they are in the file.
        cache_path: the cached conversion read (`bevpf_core.geo.prepare.open_utm_file`); None when the
            file is read as it is.
        from_cache: True when the conversion existed already (this open did not warp anything).
    """

    path: Path
    crs: str
    reprojected: bool = False
    cache_path: Path | None = None
    from_cache: bool = False


# --------------------------------------------------------------------------------------------- writing


def check_raster(
    image, valid, epsg: int, west_utm: float, north_utm: float, res_m_per_px: float, *, where: str
) -> tuple[np.ndarray, np.ndarray | None]:
    """Check a north-up UTM raster (see the module docstring) and return `(image, valid)` as arrays.

    Raises:
        ValueError: naming `where` and what is wrong: the image is not a non-empty (H, W, 3) uint8
            array, `valid` is not an (H, W) bool array (None is allowed), the zone is not a WGS 84 UTM
            zone, the resolution is not positive or the origin not finite.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or 0 in image.shape:
        raise ValueError(f"{where}: image must be a non-empty (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != image.shape[:2] or valid.dtype != np.bool_:
            raise ValueError(f"{where}: valid must be a {image.shape[:2]} bool array, got {valid.shape} {valid.dtype}")
    if not is_utm_epsg(int(epsg)):
        raise ValueError(f"{where}: EPSG:{epsg} is not a WGS 84 UTM zone (326zz / 327zz)")
    if not (np.isfinite(res_m_per_px) and res_m_per_px > 0):
        raise ValueError(f"{where}: res_m_per_px must be positive, got {res_m_per_px}")
    if not (np.isfinite(west_utm) and np.isfinite(north_utm)):
        raise ValueError(f"{where}: the origin ({west_utm}, {north_utm}) is not finite")
    return image, valid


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
    image, valid = check_raster(image, valid, epsg, west_utm, north_utm, res_m_per_px, where=f"save_geotiff({path})")
    height, width = image.shape[:2]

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


def check_resolution(path: Path, res_m_per_px: Resolution) -> Resolution:
    """`res_m_per_px` as "auto", None or a positive float; a ValueError naming `path` otherwise."""
    if res_m_per_px is None or (isinstance(res_m_per_px, str) and res_m_per_px == "auto"):
        return res_m_per_px
    try:
        res = float(res_m_per_px)
    except (TypeError, ValueError):
        res = float("nan")
    if not (np.isfinite(res) and res > 0):
        raise ValueError(f"{path}: res_m_per_px must be positive, None or 'auto', got {res_m_per_px!r}")
    return res


def open_geotiff(path: Path) -> rasterio.DatasetReader:
    """`rasterio.open(path)` with errors that name the file.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is a folder or not a raster GDAL can read.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"map GeoTIFF {path} does not exist")
    if not path.is_file():
        raise ValueError(f"map GeoTIFF {path} is not a file")
    try:
        return rasterio.open(path)
    except RasterioIOError as exc:
        raise ValueError(f"{path} is not a readable raster (GDAL: {exc})") from exc


@dataclass(frozen=True)
class GeoTiffInfo:
    """What `inspect_geotiff` found in a GeoTIFF."""

    bands: tuple[int, int, int]  # 1-based band indexes read as R, G, B ((1, 1, 1) for grey)
    crs: CRS
    crs_name: str
    epsg: int | None  # set only when the CRS is a WGS 84 UTM zone
    north_up_square: bool
    overviews: tuple[int, ...] = ()  # decimation factors of the file's overviews


def inspect_geotiff(ds: rasterio.DatasetReader, path: Path) -> GeoTiffInfo:
    """Check that `ds` (opened from `path`) is a supported orthophoto; ValueErrors name the file."""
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
    return GeoTiffInfo(
        bands=bands,
        crs=crs,
        crs_name=f"EPSG:{epsg}" if epsg is not None else crs.name,
        epsg=epsg if is_utm_epsg(epsg) else None,
        north_up_square=north_up_square,
        overviews=tuple(ds.overviews(bands[0])),
    )


def choose_target(
    ds: rasterio.DatasetReader, src: GeoTiffInfo, path: Path, res_m_per_px: Resolution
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


def target_grid(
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
