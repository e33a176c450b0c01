"""Heights of a draped world: the terrain and the vegetation / objects raised above it, on the map grid.

Two sources:

- **From the photo** (`vegetation_probability`, `heights_from_photo`): tree and bush crowns in an
  aerial photo are darker than the open ground around them (leaf shade, self-shadow), textured at the
  metre scale (crowns are clumps; grass, soil, roads and roofs are smooth), and — in leaf-on imagery —
  greener than soil, roads and roofs. The cues, each a robust z-score over the photo:

  - *local darkness*: luminance below its ~8 m neighbourhood (crowns, and the shadows they cast);
  - *absolute darkness*: luminance below the photo's median ground;
  - *texture*: local standard deviation of luminance over ~2 m, opened with a ~3 m window so thin edges
    (field boundaries, road and roof outlines) drop out and only textured patches remain;
  - *greenness*: excess green (2g − r − b) of the chromaticity — a weak cue (it fails on leaf-off
    imagery, where grass is greener than the bare crowns), used only to veto grey, bright pixels
    (roads, roofs, gravel).

  They are combined into a logistic score, the probability `p`. Pixels with `p > 0.5` are opened
  (~1.2 m radius) and blobs smaller than `min_blob_m2` are dropped. A blob's height profile rises with
  the distance from its edge (a dome: `h = H · sqrt(min(d / crown_radius, 1))`), its peak `H` drawn
  per blob: small blobs are bushes (`bush_height_m`), large ones trees (`tree_height_m`), modulated
  by the local luminance (sunlit crown tops higher) and a little smooth noise.

- **From a raster** (`height_from_raster`): a canopy height model (CHM: metres above ground), a
  surface model (DSM: elevations; the ground is its lower envelope over `dsm_ground_window_m`, the
  objects what rises above it) or a terrain height map (elevations of the ground; vegetation then
  still comes from the photo). Any CRS; resampled bilinearly onto the map grid; `scale` converts
  its units to metres (e.g. a uint8 relative height map whose vertical scale is unknown).

Convention: every raster is on the map grid (row 0 north, columns east, `res_m_per_px` square
pixels), float32 metres. `terrain_m` is relative (its minimum over the valid area is 0);
`object_m` is the height above the terrain (0 on open ground).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage as ndi

from bevpf_core.geo.geomap import GeoMap

__all__ = [
    "HEIGHT_KINDS",
    "HeightKind",
    "HeightModel",
    "PhotoHeightConfig",
    "estimate_heights",
    "height_from_raster",
    "heights_from_photo",
    "vegetation_probability",
]

HeightKind = Literal["chm", "dsm", "terrain"]
"""What a height raster holds: `chm` heights of objects above the ground; `dsm` surface elevations
(ground + objects); `terrain` ground elevations only (objects are then estimated from the photo)."""
HEIGHT_KINDS: tuple[str, ...] = ("chm", "dsm", "terrain")

_OBJECT_MIN_M = 0.3  # raster heights below this are ground (CHM / DSM noise)


class PhotoHeightConfig(BaseModel):
    """How vegetation heights are estimated from the photo (all lengths in metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    threshold: float = Field(0.0, ge=-5, le=5)
    """Offset of the logistic score (higher: fewer pixels count as vegetation)."""
    tree_height_m: tuple[float, float] = (7.0, 16.0)
    """Range of tree heights (drawn per blob)."""
    bush_height_m: tuple[float, float] = (1.2, 2.8)
    """Range of bush heights (drawn per blob)."""
    bush_max_area_m2: float = Field(30.0, ge=0)
    """Blobs up to this area are bushes, larger ones trees."""
    min_blob_m2: float = Field(4.0, ge=0)
    """Blobs smaller than this are dropped (noise, single dark pixels)."""
    crown_radius_m: float = Field(2.5, gt=0)
    """Distance from a blob's edge over which its height rises to the peak."""


@dataclass(frozen=True)
class HeightModel:
    """The heightfield of a draped world, on the map grid.

    Attributes:
        terrain_m: (H, W) float32 ground elevation, metres, minimum 0 over the valid area.
        object_m: (H, W) float32 height of vegetation and objects above the ground, metres (0: open).
        vegetation_prob: (H, W) float32 in [0, 1]: the photo's vegetation probability (zeros when the
            objects came from a CHM / DSM raster).
        source: how the objects were made: "photo", "chm" or "dsm"; "+terrain" appended when the
            terrain came from a raster.
    """

    terrain_m: np.ndarray
    object_m: np.ndarray
    vegetation_prob: np.ndarray
    source: str

    @property
    def surface_m(self) -> np.ndarray:
        """(H, W) float32 terrain + objects, metres."""
        return (self.terrain_m + self.object_m).astype(np.float32)


# ------------------------------------------------------------------------------------------- photo


def _robust_z(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(x − median) / (1.4826 · MAD) over `mask` (float32)."""
    values = x[mask] if mask.any() else x.ravel()
    med = float(np.median(values))
    mad = float(np.median(np.abs(values - med))) * 1.4826
    return ((x - med) / max(mad, 1e-4)).astype(np.float32)


def _fill_invalid(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid pixels take the value of the nearest valid one (so filters do not see the no-data fill)."""
    if valid.all() or not valid.any():
        return x
    idx = ndi.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return x[tuple(idx)]


def vegetation_probability(image: np.ndarray, valid: np.ndarray, res_m_per_px: float) -> np.ndarray:
    """Probability that a pixel of an aerial photo is raised vegetation (a tree or bush crown).

    Args:
        image: (H, W, 3) uint8 RGB, row 0 north.
        valid: (H, W) bool; invalid pixels get probability 0.
        res_m_per_px: pixel side, metres (the cues' windows are metric).

    Returns:
        (H, W) float32 in [0, 1].
    """
    res = float(res_m_per_px)
    rgb = _fill_invalid(image.astype(np.float32) / 255.0, valid)
    lum = rgb.mean(axis=-1)

    def blur(x: np.ndarray, sigma_m: float) -> np.ndarray:
        return ndi.gaussian_filter(x, max(sigma_m / res, 0.5), mode="nearest")

    # Texture: local std of luminance over ~2 m, opened over ~3 m (thin edges drop out).
    w = max(3, round(2.0 / res))
    mean = ndi.uniform_filter(lum, w, mode="nearest")
    sq = ndi.uniform_filter(lum * lum, w, mode="nearest")
    texture = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    k = max(3, round(3.0 / res) | 1)
    texture = blur(ndi.grey_opening(texture, size=(k, k)), 1.0)
    lum_s = blur(lum, 0.8)
    lum_spread = float(np.median(np.abs(lum[valid] - np.median(lum[valid])))) * 1.4826 if valid.any() else 0.1
    local_dark = (blur(lum, 8.0) - lum_s) / max(lum_spread, 1e-3)
    abs_dark = -_robust_z(lum_s, valid)
    z_texture = _robust_z(texture, valid)
    chroma = np.stack([blur(rgb[..., c], 1.0) for c in range(3)], axis=-1)
    total = chroma.sum(axis=-1) + 1e-3
    exg = (2.0 * chroma[..., 1] - chroma[..., 0] - chroma[..., 2]) / total
    grey_bright = np.clip(-_robust_z(exg, valid), 0, 4) * np.clip(-abs_dark, 0, 4)  # grey and bright: roads, roofs
    score = (
        1.0 * np.clip(local_dark, -3, 6)
        + 0.5 * np.clip(z_texture, -3, 6)
        + 0.5 * np.clip(abs_dark, -3, 3)
        - 0.5 * grey_bright
        - 2.0
    )
    prob = 1.0 / (1.0 + np.exp(-2.0 * score))
    prob[~valid] = 0.0
    return prob.astype(np.float32)


def heights_from_photo(
    image: np.ndarray,
    valid: np.ndarray,
    res_m_per_px: float,
    config: PhotoHeightConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Vegetation heights estimated from an aerial photo (see the module docstring).

    Args:
        image: (H, W, 3) uint8 RGB. valid: (H, W) bool. res_m_per_px: pixel side, metres.
        config: thresholds and height ranges.
        rng: draws the per-blob heights and the crown noise.

    Returns:
        object_m: (H, W) float32 heights above the ground, metres (0 on open ground and invalid pixels).
        prob: (H, W) float32 vegetation probability.
    """
    res = float(res_m_per_px)
    prob = vegetation_probability(image, valid, res)
    # A score offset `threshold` is the probability level sigmoid(2 · threshold).
    mask = prob > 1.0 / (1.0 + np.exp(-2.0 * config.threshold))
    radius_px = max(1, round(1.2 / res))
    yy, xx = np.mgrid[-radius_px : radius_px + 1, -radius_px : radius_px + 1]
    disk = xx * xx + yy * yy <= radius_px * radius_px
    mask = ndi.binary_opening(mask, structure=disk) & valid
    labels, count = ndi.label(mask)
    object_m = np.zeros(mask.shape, np.float32)
    if count == 0:
        return object_m, prob
    area_m2 = np.bincount(labels.ravel(), minlength=count + 1).astype(np.float64) * res * res
    keep = area_m2 >= config.min_blob_m2
    keep[0] = False
    mask = keep[labels]
    labels = np.where(mask, labels, 0)
    # Per-blob peak height: bushes for small blobs, trees for large ones.
    is_bush = area_m2 <= config.bush_max_area_m2
    peak = np.where(
        is_bush,
        rng.uniform(*config.bush_height_m, size=count + 1),
        rng.uniform(*config.tree_height_m, size=count + 1),
    ).astype(np.float32)
    peak[0] = 0.0
    dist_m = ndi.distance_transform_edt(mask) * res
    dome = np.sqrt(np.clip(dist_m / config.crown_radius_m, 0.0, 1.0))
    # Crown detail: brighter (sunlit) pixels of a crown stand a little higher, plus smooth noise.
    lum = image.astype(np.float32).mean(axis=-1) / 255.0
    lum_local = ndi.gaussian_filter(lum, max(1.0 / res, 0.5))
    bright = np.clip((lum_local - ndi.gaussian_filter(lum, max(4.0 / res, 0.5))) * 4.0, -0.15, 0.15)
    noise = ndi.gaussian_filter(rng.standard_normal(mask.shape).astype(np.float32), max(1.5 / res, 0.5))
    noise /= max(float(noise.std()), 1e-6)
    detail = 1.0 + bright + 0.06 * noise
    object_m = (peak[labels] * dome * detail).astype(np.float32)
    object_m[~mask] = 0.0
    object_m = ndi.gaussian_filter(object_m, 0.6)  # anti-alias the blob edges
    object_m[object_m < 0.05] = 0.0
    return object_m.astype(np.float32), prob


# ------------------------------------------------------------------------------------------ raster


def height_from_raster(path: Path | str, geomap: GeoMap, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A single-band height raster (any CRS, any resolution) resampled bilinearly onto the map grid.

    Args:
        path: a GeoTIFF (or any raster GDAL reads with a CRS and a geotransform); band 1 is read.
        geomap: the map whose grid (UTM zone, origin, resolution, size) the result follows.
        scale: metres per raster unit.

    Returns:
        heights: (H, W) float32 metres (scaled; 0 where there is no data).
        covered: (H, W) bool, False where the raster has no data or does not reach.

    Raises:
        FileNotFoundError: no such file. ValueError: not a raster, no CRS or geotransform.
    """
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.errors import RasterioIOError
    from rasterio.transform import Affine
    from rasterio.warp import reproject

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"height raster {path} does not exist")
    try:
        ds = rasterio.open(path)
    except RasterioIOError as exc:
        raise ValueError(f"height raster {path} is not a readable raster (GDAL: {exc})") from exc
    with ds:
        if ds.crs is None or ds.transform.is_identity:
            raise ValueError(f"height raster {path} has no CRS or geotransform; it cannot be placed on the map")
        band = ds.read(1).astype(np.float32)
        data_mask = ds.read_masks(1) > 0
        if ds.nodata is not None and np.isfinite(ds.nodata):
            data_mask &= band != np.float32(ds.nodata)
        data_mask &= np.isfinite(band)
        src_transform, src_crs = ds.transform, ds.crs
    h, w = geomap.shape
    west, _, _, north = geomap.bounds_utm
    res = geomap.res_m_per_px
    dst_transform = Affine(res, 0.0, west, 0.0, -res, north)
    dst = np.full((h, w), np.nan, np.float32)
    band = np.where(data_mask, band, np.nan).astype(np.float32)
    reproject(
        source=band,
        destination=dst,
        src_transform=src_transform,
        src_crs=src_crs,
        src_nodata=np.nan,
        dst_transform=dst_transform,
        dst_crs=f"EPSG:{geomap.epsg}",
        dst_nodata=np.nan,
        resampling=Resampling.bilinear,
    )
    covered = np.isfinite(dst)
    if not covered.any():
        raise ValueError(f"height raster {path} does not overlap the map (EPSG:{geomap.epsg}, bounds {geomap.bounds_utm})")
    return np.where(covered, dst * np.float32(scale), 0.0).astype(np.float32), covered


def _ground_of_dsm(dsm: np.ndarray, res: float, window_m: float) -> np.ndarray:
    """The ground under a surface model: its grey opening over `window_m`, smoothed."""
    k = max(3, round(window_m / res) | 1)
    ground = ndi.grey_opening(dsm, size=(k, k))
    return ndi.gaussian_filter(ground, k / 4.0, mode="nearest")


def estimate_heights(
    geomap: GeoMap,
    *,
    height_path: Path | str | None = None,
    height_kind: HeightKind = "chm",
    height_scale: float = 1.0,
    photo: PhotoHeightConfig | None = None,
    rng: np.random.Generator,
    dsm_ground_window_m: float = 30.0,
) -> HeightModel:
    """The terrain and object heights of a map, from a height raster where given, else from the photo.

    Args:
        geomap: the map (its image, validity mask and grid).
        height_path: a height raster, or None (flat terrain, vegetation from the photo).
        height_kind: what the raster holds (`HeightKind`).
        height_scale: metres per raster unit.
        photo: the photo-based estimate's parameters (default `PhotoHeightConfig()`).
        rng: draws the photo estimate's per-blob heights.
        dsm_ground_window_m: for a DSM, the window of the lower envelope taken as the ground (wider
            than the largest object).

    Returns:
        The `HeightModel`.

    Raises:
        ValueError: an unknown `height_kind`, a non-positive scale, or a raster that does not fit.
    """
    if height_kind not in HEIGHT_KINDS:
        raise ValueError(f"height_kind {height_kind!r}: expected one of {', '.join(HEIGHT_KINDS)}")
    if not (np.isfinite(height_scale) and height_scale > 0):
        raise ValueError(f"height_scale must be a positive number of metres per raster unit, got {height_scale}")
    photo = photo or PhotoHeightConfig()
    photo_rgb, valid = geomap.full_raster()
    shape = geomap.shape
    terrain = np.zeros(shape, np.float32)
    res = geomap.res_m_per_px
    source = "photo"
    if height_path is None or height_kind == "terrain":
        objects, prob = heights_from_photo(photo_rgb, valid, res, photo, rng)
    if height_path is not None:
        raster, covered = height_from_raster(height_path, geomap, height_scale)
        raster = _fill_invalid(raster, covered)
        if height_kind == "chm":
            objects = np.where(raster > _OBJECT_MIN_M, raster, 0.0).astype(np.float32)
            prob = np.zeros(shape, np.float32)
            source = "chm"
        elif height_kind == "dsm":
            ground = _ground_of_dsm(raster, res, dsm_ground_window_m)
            above = raster - ground
            objects = np.where(above > _OBJECT_MIN_M, above, 0.0).astype(np.float32)
            terrain = ground.astype(np.float32)
            prob = np.zeros(shape, np.float32)
            source = "dsm"
        else:
            terrain = ndi.gaussian_filter(raster, 1.0, mode="nearest").astype(np.float32)
            source = "photo+terrain"
        objects[~valid] = 0.0
    base = float(terrain[valid].min()) if valid.any() else float(terrain.min())
    terrain = (terrain - base).astype(np.float32)
    return HeightModel(terrain, objects.astype(np.float32), prob.astype(np.float32), source)
