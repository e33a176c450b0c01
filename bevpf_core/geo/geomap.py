"""`GeoMap`: a geo-referenced orthophoto as a north-up metric UTM raster, with frames and crops.

Frames (docs/conventions.md):
- **UTM**: easting `x`, northing `y` in metres, float64, in the zone `GeoMap.epsg`.
- **map-local**: `utm - origin_utm`, metres; `origin_utm` is the centre of the map's bounds. Tensors
  hold map-local coordinates only (float32 keeps millimetres within ±16 km of the origin).
- **pixel**: continuous `(col, row)`; pixel `(c, r)` covers `[c, c+1) × [r, r+1)` and has its centre at
  `(c + 0.5, r + 0.5)`; `(0, 0)` is the map's north-west corner; rows grow southwards, columns eastwards.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bevpf_core.geo.geotiff import (
    MapSource,
    Resolution,
    check_raster,
    save_geotiff,
)
from bevpf_core.geo.prepare import open_utm_file
from bevpf_core.geo.raster import (
    DEFAULT_CACHE_MB,
    ArraySource,
    BlockCache,
    FileSource,
    PixelSource,
    level_shape,
)
from bevpf_core.geo.utm import latlon_to_utm, utm_to_latlon, utm_zone_name

if TYPE_CHECKING:
    from bevpf_core.config.schema import MapConfig

__all__ = ["FULL_RASTER_MAX_PX", "GeoMap", "MapCrop"]

FULL_RASTER_MAX_PX = 2**28
"""Most pixels `GeoMap.full_raster` reads at once (268 Mpx, 0.8 GB of RGB: about 15 km² at 0.25 m/px)."""


def _points(xy, name: str) -> np.ndarray:
    """`xy` as a float64 array of shape (..., 2), or a ValueError naming the argument."""
    arr = np.asarray(xy, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2), got {arr.shape}")
    return arr


def _apply_affine(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3×3 affine `T` to points `xy` of shape (..., 2); returns (..., 2) float64."""
    return xy @ T[:2, :2].T + T[:2, 2]


@dataclass(frozen=True, eq=False)
class MapCrop:
    """A north-up square crop of a `GeoMap`, aligned to the map's pixel grid.

    Attributes:
        image: (S, S, 3) uint8 RGB, row 0 north; 0 where `valid` is False.
        valid: (S, S) bool; False beyond the map's edge and where the map itself is invalid.
        T_local_crop: (3, 3) float64 affine mapping continuous crop pixel coordinates `(col, row)`
            (pixel centres at +0.5) to map-local metres `(x, y)`.
        T_crop_local: (3, 3) float64, the inverse of `T_local_crop`.
        offset_px: (col, row) of the map pixel that is crop pixel (0, 0); may be negative or beyond the
            map when the crop reaches past its edge.
        res_m_per_px: pixel side in metres (the map's).

    Convention: `T_local_crop = [[res, 0, x0], [0, -res, y0], [0, 0, 1]]`, with `(x0, y0)` the map-local
    position of the crop's north-west corner; the crop centre is crop pixel coordinate `(S/2, S/2)`.
    """

    image: np.ndarray
    valid: np.ndarray
    T_local_crop: np.ndarray
    T_crop_local: np.ndarray
    offset_px: tuple[int, int]
    res_m_per_px: float

    @property
    def size_px(self) -> int:
        """Side S of the crop, pixels."""
        return int(self.image.shape[0])

    @property
    def center_local_xy(self) -> np.ndarray:
        """(2,) float64 map-local position of the crop centre (the snapped centre, see `GeoMap.crop`)."""
        half = self.size_px / 2.0
        return _apply_affine(self.T_local_crop, np.array([half, half]))

    def crop_to_local(self, cr) -> np.ndarray:
        """Continuous crop pixel coordinates `(..., 2)` (col, row) → map-local metres `(..., 2)`."""
        return _apply_affine(self.T_local_crop, _points(cr, "cr"))

    def local_to_crop(self, xy_local) -> np.ndarray:
        """Map-local metres `(..., 2)` → continuous crop pixel coordinates `(..., 2)` (col, row)."""
        return _apply_affine(self.T_crop_local, _points(xy_local, "xy_local"))


class GeoMap:
    """A geo-referenced orthophoto as a north-up raster with square metric pixels in a WGS 84 UTM zone.

    Open a GeoTIFF with `GeoMap.open` (any CRS; maps not on a UTM grid are converted once into a cached
    Cloud-Optimized GeoTIFF), or build one from arrays. Pixels are read by windows (`read`, `crop`,
    `overview`, `valid_at`) through a cache of decoded blocks with a byte budget, so a map of any size
    costs about that budget in memory; zoomed-out reads come from the file's overviews. One map can be
    shared between threads.

    Convention: pixel `(c, r)` has its centre at continuous pixel coordinates `(c + 0.5, r + 0.5)`;
    `(0, 0)` is the north-west corner at UTM `(west, north)`; `x_utm = west + col · res`,
    `y_utm = north − row · res`. Map-local coordinates are `utm − origin_utm`, with `origin_utm` the
    centre of `bounds_utm`. Level k of the map has one pixel per `2**k × 2**k` map pixels
    (`bevpf_core.geo.raster`).

    Args:
        image: (H, W, 3) uint8 RGB, row 0 north.
        valid: (H, W) bool, or None for all valid. Invalid pixels of `image` are set to 0.
        epsg: the WGS 84 UTM zone (326zz north, 327zz south).
        west_utm, north_utm: UTM easting / northing (m) of the map's north-west corner.
        res_m_per_px: pixel side, metres.
        source: where the pixels came from (set by `open`); None for a map built from arrays.
    """

    def __init__(
        self,
        image: np.ndarray,
        valid: np.ndarray | None,
        *,
        epsg: int,
        west_utm: float,
        north_utm: float,
        res_m_per_px: float,
        source: MapSource | None = None,
    ) -> None:
        image, valid = check_raster(image, valid, epsg, west_utm, north_utm, res_m_per_px, where="GeoMap")
        if valid is None:
            valid = np.ones(image.shape[:2], dtype=bool)
        image, valid = image.copy(), valid.copy()
        image[~valid] = 0
        image.setflags(write=False)
        valid.setflags(write=False)
        self._init(ArraySource(image, valid), epsg, west_utm, north_utm, res_m_per_px, source, DEFAULT_CACHE_MB)

    def _init(self, pixels: PixelSource, epsg, west_utm, north_utm, res_m_per_px, source, cache_mb: float) -> None:
        self._pixels = pixels
        self._blocks = BlockCache(pixels, cache_mb)
        self._shape = pixels.shape
        self._epsg = int(epsg)
        self._res = float(res_m_per_px)
        self._west = float(west_utm)
        self._north = float(north_utm)
        height, width = self._shape
        self._origin_utm = np.array(
            [self._west + width * self._res / 2, self._north - height * self._res / 2]
        )
        self._origin_utm.setflags(write=False)
        self._source = source
        self._open_args: dict | None = None

    # ------------------------------------------------------------------------------------ construction

    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        res_m_per_px: Resolution = "auto",
        cache_dir: str | os.PathLike | None = None,
        cache_mb: float = DEFAULT_CACHE_MB,
    ) -> GeoMap:
        """Open a GeoTIFF orthophoto in any CRS as a north-up UTM map, read by windows.

        Args:
            path: an 8-bit RGB, RGBA (alpha → invalid), grey or grey + alpha GeoTIFF; no-data → invalid.
                A tiled GeoTIFF with overviews (`bevpf map prepare` writes one) opens at once whatever
                its size; a stripped one without overviews works too, zoomed-out views are slower.
            res_m_per_px: "auto" (default): UTM maps keep their native resolution, other maps are
                reprojected at 0.3 m/px; None: the native metric resolution for every map (the true
                ground size of the source pixels); a float: exactly that resolution (UTM maps resampled
                when different). `res_m_per_px` of the result always holds the resolution in use.
            cache_dir: folder of the conversion cache; None: `.bevpf-cache` beside the input, or the
                user cache folder when that is not writable.
            cache_mb: byte budget (MiB) of the decoded-block cache.

        Returns:
            The map; its `source` tells how it was loaded (converted, from the cache, …).

        Raises:
            FileNotFoundError, ValueError: the file is missing or not a supported orthophoto (see
                `bevpf_core.geo.geotiff.inspect_geotiff`); every message names the file.
        """
        file, source = open_utm_file(path, res_m_per_px=res_m_per_px, cache_dir=cache_dir)
        pixels = FileSource(file)
        t = pixels.transform
        geomap = cls.__new__(cls)
        geomap._init(pixels, pixels.info.epsg, t.c, t.f, t.a, source, cache_mb)
        geomap._open_args = {"path": Path(path), "res_m_per_px": res_m_per_px, "cache_dir": cache_dir,
                             "cache_mb": cache_mb}
        return geomap

    @classmethod
    def from_config(cls, config: MapConfig) -> GeoMap:
        """Open the map of a `MapConfig` (`path`, `res_m_per_px`, `cache_dir`, `block_cache_mb`).

        `MapConfig.res_m_per_px` is a number, so every map — UTM ones included — comes out at exactly
        that resolution (see `open`).
        """
        if config.path is None:
            raise ValueError("map.path is not set: give the orthophoto GeoTIFF (--map or --set map.path=...)")
        return cls.open(config.path, res_m_per_px=config.res_m_per_px, cache_dir=config.cache_dir,
                        cache_mb=config.block_cache_mb)

    def __getstate__(self) -> dict:
        """Pickled as its opening arguments (a file map is reopened) or its arrays (an in-memory map)."""
        if self._open_args is not None:
            return {"open": self._open_args}
        pixels = self._pixels
        assert isinstance(pixels, ArraySource)
        return {"arrays": (pixels.image, pixels.valid), "epsg": self._epsg, "west": self._west,
                "north": self._north, "res": self._res, "source": self._source}

    def __setstate__(self, state: dict) -> None:
        if "open" in state:
            self.__dict__.update(GeoMap.open(**state["open"]).__dict__)
            return
        image, valid = state["arrays"]
        self.__init__(image, valid, epsg=state["epsg"], west_utm=state["west"], north_utm=state["north"],
                      res_m_per_px=state["res"], source=state["source"])

    def close(self) -> None:
        """Release the file (a file map); later reads fail. In-memory maps need no closing."""
        if isinstance(self._pixels, FileSource):
            self._pixels.close()

    def __enter__(self) -> GeoMap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save(self, path: str | os.PathLike) -> Path:
        """Write the map as an RGBA GeoTIFF (alpha = `valid`) with `save_geotiff` (maps that fit in memory)."""
        image, valid = self.full_raster()
        return save_geotiff(path, image, valid, self._epsg, self._west, self._north, self._res)

    def __repr__(self) -> str:
        height, width = self.shape
        source = f", source={str(self._source.path)!r}" if self._source else ""
        return f"GeoMap(zone={self.zone}, shape=({height}, {width}), res_m_per_px={self._res:.4f}{source})"

    # ------------------------------------------------------------------------------------------ pixels

    def read(self, col0: int, row0: int, width: int, height: int, level: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """A window of the map, at full resolution (level 0) or decimated by `2**level`.

        Args:
            col0, row0: the window's north-west pixel, in the pixels of `level` (may be negative).
            width, height: its size in those pixels.
            level: 0 for map pixels; k for one pixel per `2**k × 2**k` map pixels (area average).

        Returns:
            `(image (height, width, 3) uint8, valid (height, width) bool)`, fresh arrays; beyond the map
            the image is 0 and `valid` False.
        """
        if width < 0 or height < 0 or level < 0:
            raise ValueError(f"GeoMap.read: width, height and level must be >= 0, got {width}, {height}, {level}")
        return self._blocks.read(int(col0), int(row0), int(width), int(height), int(level))

    def level_shape(self, level: int) -> tuple[int, int]:
        """(H, W) of the map at `level` (see `read`)."""
        return level_shape(self._shape, level)

    def level_for(self, max_px: int) -> int:
        """The finest level at which the whole map fits in `max_px` on its longer side."""
        level = 0
        while max(self.level_shape(level)) > max_px and (1 << level) < max(self._shape):
            level += 1
        return level

    def overview(self, max_px: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The whole map at `level_for(max_px)`: `(image, valid, level)` (for figures and thumbnails)."""
        level = self.level_for(max_px)
        height, width = self.level_shape(level)
        image, valid = self.read(0, 0, width, height, level)
        return image, valid, level

    def read_fitting(self, col0: int, row0: int, col1: int, row1: int, max_px: int
                     ) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
        """The map pixels `[col0, col1) × [row0, row1)` at the finest level that fits `max_px` per side.

        Returns:
            `(image, valid, (c0, r0, c1, r1))`: the pixels read and the map-pixel window they cover
            (the asked window widened to the level's pixel grid).
        """
        span = max(col1 - col0, row1 - row0, 1)
        level = 0
        while -(-span // (1 << level)) > max_px:
            level += 1
        step = 1 << level
        lc0, lr0 = col0 // step, row0 // step
        lc1, lr1 = -(-col1 // step), -(-row1 // step)
        image, valid = self.read(lc0, lr0, lc1 - lc0, lr1 - lr0, level)
        return image, valid, (lc0 * step, lr0 * step, lc1 * step, lr1 * step)

    def valid_at(self, cr) -> np.ndarray:
        """Validity of integer pixels `cr` (..., 2) (col, row): False beyond the map and where it has no data."""
        return self._blocks.valid_at(np.asarray(cr))

    def full_raster(self, max_pixels: int = FULL_RASTER_MAX_PX) -> tuple[np.ndarray, np.ndarray]:
        """The whole map at full resolution, for whole-map work on small maps (draping a world).

        Raises:
            ValueError: the map has more than `max_pixels` pixels (read it by windows instead).
        """
        height, width = self._shape
        if height * width > max_pixels:
            raise ValueError(
                f"{self!r} has {height * width / 1e6:.0f} Mpx, more than the {max_pixels / 1e6:.0f} Mpx read "
                f"whole; this operation needs a smaller map (crop it, e.g. `gdal_translate -srcwin`)"
            )
        if isinstance(self._pixels, ArraySource):
            return self._pixels.image, self._pixels.valid
        return self.read(0, 0, width, height)

    @property
    def overviews(self) -> tuple[int, ...]:
        """Decimation factors of the file's overviews (empty for in-memory maps and files without)."""
        return self._pixels.overviews if isinstance(self._pixels, FileSource) else ()

    @property
    def cache_stats(self) -> dict[str, int]:
        """Block cache counters: `hits`, `misses`, `bytes` held now and `budget` bytes."""
        return {"hits": self._blocks.hits, "misses": self._blocks.misses, "bytes": self._blocks.nbytes,
                "budget": self._blocks.budget_bytes}

    # ------------------------------------------------------------------------------------- properties

    @property
    def source(self) -> MapSource | None:
        """Where the pixels came from (file, CRS, reprojected, cache); None for a map built from arrays."""
        return self._source

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return self._shape

    @property
    def epsg(self) -> int:
        """EPSG code of the UTM zone (326zz north, 327zz south)."""
        return self._epsg

    @property
    def zone(self) -> str:
        """The UTM zone as text, e.g. '19N' or '50S'."""
        return utm_zone_name(self._epsg)

    @property
    def res_m_per_px(self) -> float:
        """Pixel side in metres (pixels are square)."""
        return self._res

    @property
    def bounds_utm(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) UTM metres of the map's outer edges."""
        height, width = self.shape
        return (self._west, self._north - height * self._res, self._west + width * self._res, self._north)

    @property
    def origin_utm(self) -> np.ndarray:
        """(2,) float64 UTM (easting, northing) of the map-local origin: the centre of `bounds_utm`."""
        return self._origin_utm

    @property
    def T_utm_pixel(self) -> np.ndarray:
        """(3, 3) float64 affine: continuous pixel (col, row) → UTM (x, y)."""
        return np.array([[self._res, 0.0, self._west], [0.0, -self._res, self._north], [0.0, 0.0, 1.0]])

    @property
    def T_local_pixel(self) -> np.ndarray:
        """(3, 3) float64 affine: continuous pixel (col, row) → map-local (x, y) metres."""
        T = self.T_utm_pixel
        T[:2, 2] -= self._origin_utm
        return T

    # ------------------------------------------------------------------------------------- transforms

    def pixel_to_utm(self, cr) -> np.ndarray:
        """Continuous pixel coordinates `(..., 2)` (col, row) → UTM `(..., 2)` (x, y) float64 metres."""
        cr = _points(cr, "cr")
        return np.stack([self._west + cr[..., 0] * self._res, self._north - cr[..., 1] * self._res], axis=-1)

    def utm_to_pixel(self, xy_utm) -> np.ndarray:
        """UTM `(..., 2)` (x, y) metres → continuous pixel coordinates `(..., 2)` (col, row) float64."""
        xy = _points(xy_utm, "xy_utm")
        col = (xy[..., 0] - self._west) / self._res
        row = (self._north - xy[..., 1]) / self._res
        return np.stack([col, row], axis=-1)

    def utm_to_local(self, xy_utm) -> np.ndarray:
        """UTM `(..., 2)` → map-local `(..., 2)` metres (`utm − origin_utm`), float64."""
        return _points(xy_utm, "xy_utm") - self._origin_utm

    def local_to_utm(self, xy_local) -> np.ndarray:
        """Map-local `(..., 2)` metres → UTM `(..., 2)` metres (`local + origin_utm`), float64."""
        return _points(xy_local, "xy_local") + self._origin_utm

    def pixel_to_local(self, cr) -> np.ndarray:
        """Continuous pixel coordinates `(..., 2)` (col, row) → map-local `(..., 2)` metres, float64."""
        return _apply_affine(self.T_local_pixel, _points(cr, "cr"))

    def local_to_pixel(self, xy_local) -> np.ndarray:
        """Map-local `(..., 2)` metres → continuous pixel coordinates `(..., 2)` (col, row), float64."""
        return self.utm_to_pixel(self.local_to_utm(xy_local))

    def latlon_to_local(self, lat_deg, lon_deg) -> np.ndarray:
        """WGS 84 latitude/longitude (degrees, scalars or arrays of shape (...)) → map-local (..., 2) m."""
        easting, northing, _ = latlon_to_utm(lat_deg, lon_deg, epsg=self._epsg)
        return self.utm_to_local(np.stack([easting, northing], axis=-1))

    def local_to_latlon(self, xy_local) -> tuple[np.ndarray, np.ndarray]:
        """Map-local `(..., 2)` metres → WGS 84 (lat_deg, lon_deg), each of shape (...)."""
        xy = self.local_to_utm(xy_local)
        return utm_to_latlon(xy[..., 0], xy[..., 1], self._epsg)

    # ------------------------------------------------------------------------------------------ crops

    def crop(self, center_local_xy, size_px: int) -> MapCrop:
        """A north-up `size_px × size_px` crop around a map-local point, on the map's pixel grid.

        The crop is snapped to the map's pixels: its centre (crop coordinate `(S/2, S/2)`) is the grid
        point nearest to `center_local_xy` — a pixel corner when `size_px` is even, a pixel centre when
        it is odd — so the snapped centre is within `res/2` per axis of the requested one (read it from
        `MapCrop.center_local_xy`). Parts beyond the map are zeros in `image` and False in `valid`.

        Args:
            center_local_xy: (2,) map-local (x, y) metres.
            size_px: side S of the crop in pixels.

        Returns:
            The crop with its `T_local_crop` (crop pixel → map-local metres) and inverse.
        """
        size = int(size_px)
        if size <= 0 or size != size_px:
            raise ValueError(f"crop size_px must be a positive integer, got {size_px!r}")
        center = _points(center_local_xy, "center_local_xy")
        if center.shape != (2,) or not np.all(np.isfinite(center)):
            raise ValueError(f"crop center_local_xy must be a finite (2,) point, got {center!r}")
        col_c, row_c = self.local_to_pixel(center)
        col0 = int(np.floor(col_c - size / 2 + 0.5))  # nearest integer offset: round half up
        row0 = int(np.floor(row_c - size / 2 + 0.5))

        image, valid = self.read(col0, row0, size, size)

        T_local_crop = self.T_local_pixel
        T_local_crop[:2, 2] += T_local_crop[:2, :2] @ np.array([col0, row0], dtype=np.float64)
        res = self._res
        x0, y0 = T_local_crop[:2, 2]
        T_crop_local = np.array([[1.0 / res, 0.0, -x0 / res], [0.0, -1.0 / res, y0 / res], [0.0, 0.0, 1.0]])
        return MapCrop(
            image=image,
            valid=valid,
            T_local_crop=T_local_crop,
            T_crop_local=T_crop_local,
            offset_px=(col0, row0),
            res_m_per_px=res,
        )
