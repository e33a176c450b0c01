"""`drape_world`: a dataset of RGB-D ground drives rendered from a real aerial photo.

Steps: read the photo as a north-up UTM raster (`load_photo`: a GeoTIFF in any CRS, an image with a
world file and a CRS given, or a plain image placed by a resolution and an anchor), estimate the
heights (`heights.estimate_heights`), plan routes over the open ground (`routes.plan_routes`),
simulate drifting wheel odometry and GPS (`bevpf_core.data.world.sensors`), render every frame
(`render.DrapeRenderer`, one `Appearance` per route) and write:

    OUT/dataset.yaml        the dataset manifest (`bevpf_core.data.dataset.DatasetSpec`)
    OUT/world.yaml          provenance: input file and SHA-256, parameters, seed, per-route stats
    OUT/map.tif             the photo as a UTM GeoTIFF (deflate), the map every route drives on
    OUT/bags/route_NN/      ROS 2 mcap bags (RGB jpeg, depth compressedDepth, camera info, odometry,
                            ground truth in UTM, GPS), sidecar metadata map_path "../map.tif"
    OUT/contact_sheet.png   the map with the routes by split, the heights, sample RGB + depth frames

The output depends only on the inputs and the seed (every random draw comes from a named stream).

Usage::

    from bevpf_core.data.drape import drape_world
    result = drape_world("farm.tif", "datasets/farm", seed=0)
    dataset = load_dataset("datasets/farm")

Convention: ground truth and GPS in the map's UTM zone (x east, y north, metres); headings
counter-clockwise from east in radians; internally map-local = UTM − `GeoMap.origin_utm`.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import tempfile
import warnings
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from bevpf_core.data.dataset import DATASET_NAME, DatasetSpec, MapSpec, RecordingSpec
from bevpf_core.data.drape.heights import (
    HEIGHT_KINDS,
    HeightModel,
    PhotoHeightConfig,
    estimate_heights,
)
from bevpf_core.data.drape.render import Appearance, DrapeRenderer
from bevpf_core.data.drape.routes import (
    REGION_TRAIN,
    REGION_UNSEEN,
    DrapeRoute,
    PlanGrid,
    make_plan_grid,
    plan_routes,
)
from bevpf_core.data.frame import Frame, GpsFix
from bevpf_core.data.world.generate import frame_index, prepare_out_dir, render_frame
from bevpf_core.data.world.presets import (
    CameraConfig,
    DriveConfig,
    GpsConfig,
    OdometryConfig,
)
from bevpf_core.data.world.raster import stream_rng
from bevpf_core.data.world.render import Camera, single_threaded
from bevpf_core.data.world.sensors import simulate_gps, simulate_odometry
from bevpf_core.geo.geomap import GeoMap

__all__ = [
    "DEFAULT_DRIVE",
    "DrapeResult",
    "RouteStats",
    "drape_world",
    "load_photo",
    "parse_anchor",
    "split_counts",
]

MAP_NAME = "map.tif"
WORLD_NAME = "world.yaml"
BAGS_DIR = "bags"
CONTACT_SHEET_NAME = "contact_sheet.png"
_OUTPUTS = (DATASET_NAME, WORLD_NAME, MAP_NAME, BAGS_DIR, CONTACT_SHEET_NAME)
FORMAT_VERSION = 1
START_TIME_S = 1_700_000_000.0
_MIN_MARGIN_FRAC = 0.3  # the edge margin shrinks to this share of the map's shorter side when needed

DEFAULT_DRIVE = DriveConfig(cruise_speed_mps=(1.5, 2.5), lat_accel_mps2=0.6, lateral_offset_m=0.25)
"""How the robot drives a draped route: 1.5–2.5 m/s, gentle cornering."""


# ------------------------------------------------------------------------------------------- input


def parse_anchor(text: str) -> tuple[float, float, tuple[float, float] | None]:
    """`"LAT,LON"` or `"LAT,LON@COL,ROW"` → (lat_deg, lon_deg, (col, row) or None = image centre).

    Raises:
        ValueError: not of that form, or latitude / longitude out of range.
    """
    where, _, pixel = str(text).partition("@")
    try:
        lat, lon = (float(v) for v in where.split(","))
        px = tuple(float(v) for v in pixel.split(",")) if pixel else None
        if px is not None and len(px) != 2:
            raise ValueError
    except ValueError:
        raise ValueError(
            f"anchor {text!r}: expected LAT,LON (degrees, WGS 84, where the image centre lies) or "
            "LAT,LON@COL,ROW (a given pixel)"
        ) from None
    if not (-80.0 <= lat <= 84.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"anchor {text!r}: latitude must lie in [-80, 84] (UTM) and longitude in [-180, 180]")
    return lat, lon, px  # type: ignore[return-value]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_rgba(ds) -> tuple[np.ndarray, np.ndarray]:
    """(bands (3, H, W) uint8 RGB, mask (H, W) uint8 0/255) of an 8-bit raster."""
    if any(dt != "uint8" for dt in ds.dtypes):
        raise ValueError(f"{ds.name}: bands of type {sorted(set(ds.dtypes))}; only 8-bit images are supported")
    if ds.count >= 3:
        bands = ds.read([1, 2, 3])
    elif ds.count in (1, 2):
        bands = np.repeat(ds.read([1]), 3, axis=0)
    else:
        raise ValueError(f"{ds.name}: {ds.count} bands; expected RGB, RGBA or grey")
    return bands, ds.dataset_mask()


def _write_temp_geotiff(path: Path, bands: np.ndarray, mask: np.ndarray, crs: Any, transform: Any) -> Path:
    import rasterio

    profile = {
        "driver": "GTiff",
        "width": bands.shape[2],
        "height": bands.shape[1],
        "count": 4,
        "dtype": "uint8",
        "crs": crs,
        "transform": transform,
        "photometric": "RGB",
        "alpha": "YES",
    }
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(bands, indexes=[1, 2, 3])
        dst.write(mask, 4)
    return path


def load_photo(
    path: Path | str,
    *,
    crs: str | None = None,
    res_m: float | None = None,
    anchor: str | None = None,
    map_res_m: float = 0.3,
) -> tuple[GeoMap, dict[str, Any]]:
    """Read an aerial photo as a north-up UTM `GeoMap` at its own resolution (or `map_res_m` if finer).

    Three kinds of input:
    - a geo-referenced raster with a CRS (a GeoTIFF in any CRS): reprojected to the UTM zone of its
      centre where it is not UTM already;
    - a raster with a geotransform (e.g. a PNG + `.pgw` world file) but no CRS: give `crs`
      (e.g. "EPSG:4326" for a world file in degrees); non-square metre pixels are reprojected square;
    - a plain image: give `res_m` (metres per pixel) and `anchor` ("LAT,LON" of the image centre, or
      "LAT,LON@COL,ROW" of a pixel); the image is taken as north-up with square pixels and placed in
      the WGS 84 UTM zone of the anchor (grid convergence, ≤ ~2° within a zone, is ignored).

    Args:
        path: the image.
        crs: CRS of a raster that has a geotransform but no CRS.
        res_m, anchor: how to place a plain image.
        map_res_m: photos finer than this are downsampled (area averaging) to about this resolution.

    Returns:
        (map, info): info holds the input's kind ("georeferenced", "world file", "anchored"), CRS and
        native resolution.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is no readable 8-bit image; a world file without `crs`; a plain image
            without `res_m` and `anchor`; `crs`, `res_m` or `anchor` given where they do not apply.
    """
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
    from rasterio.transform import Affine

    from bevpf_core.geo.utm import latlon_to_utm

    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"map {path} does not exist")
    if not (np.isfinite(map_res_m) and map_res_m > 0):
        raise ValueError(f"map_res_m must be positive, got {map_res_m}")
    info: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bevpf-drape-") as tmp:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NotGeoreferencedWarning)
                ds = rasterio.open(path)
        except RasterioIOError as exc:
            raise ValueError(f"map {path} is not a readable image (GDAL: {exc})") from exc
        with ds:
            has_crs = ds.crs is not None
            has_transform = not ds.transform.is_identity
            if has_crs and has_transform:
                if res_m is not None or anchor is not None:
                    raise ValueError(f"map {path} is geo-referenced ({ds.crs}); --res and --anchor apply only to a plain image")
                if crs is not None and ds.crs != rasterio.crs.CRS.from_user_input(crs):
                    raise ValueError(f"map {path} has its own CRS ({ds.crs}); --crs {crs} applies only to an image without one")
                source = path
                info.update(kind="georeferenced", crs=str(ds.crs))
            elif has_transform:
                if crs is None:
                    raise ValueError(
                        f"map {path} has a world file / geotransform but no CRS, so its coordinates cannot be "
                        "placed on the Earth: pass --crs (e.g. --crs EPSG:4326 for a world file in degrees)"
                    )
                if res_m is not None or anchor is not None:
                    raise ValueError(f"map {path} has a world file; --res and --anchor apply only to a plain image")
                try:
                    src_crs = rasterio.crs.CRS.from_user_input(crs)
                except rasterio.errors.CRSError as exc:
                    raise ValueError(f"--crs {crs!r} is not a CRS rasterio knows: {exc}") from None
                bands, mask = _read_rgba(ds)
                source = _write_temp_geotiff(Path(tmp) / "photo.tif", bands, mask, src_crs, ds.transform)
                info.update(kind="world file", crs=str(src_crs))
            else:
                if res_m is None or anchor is None:
                    raise ValueError(
                        f"map {path} is not geo-referenced (no CRS, no world file): pass --res M (metres per "
                        "pixel) and --anchor LAT,LON (where the image centre lies) to place it"
                    )
                if not (np.isfinite(res_m) and res_m > 0):
                    raise ValueError(f"--res must be a positive number of metres per pixel, got {res_m}")
                lat, lon, px = parse_anchor(anchor)
                col, row = px if px is not None else (ds.width / 2.0, ds.height / 2.0)
                easting, northing, epsg = latlon_to_utm(lat, lon)
                west = float(easting) - col * res_m
                north = float(northing) + row * res_m
                bands, mask = _read_rgba(ds)
                transform = Affine(res_m, 0.0, west, 0.0, -res_m, north)
                source = _write_temp_geotiff(Path(tmp) / "photo.tif", bands, mask, f"EPSG:{epsg}", transform)
                info.update(kind="anchored", crs=f"EPSG:{epsg}", anchor=anchor, res_m=float(res_m))
        with GeoMap.open(source, res_m_per_px=None, cache_dir=tmp) as raster:
            image, valid = raster.full_raster()  # draping renders the whole photograph
            res, epsg = raster.res_m_per_px, raster.epsg
            west_utm, _, _, north_utm = raster.bounds_utm
    info["native_res_m_per_px"] = round(float(res), 6)
    if res < map_res_m * 0.999:
        h, w = image.shape[:2]
        new_w = max(1, int(w * res / map_res_m))
        new_h = max(1, int(h * res / map_res_m))
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        valid = cv2.resize(valid.astype(np.float32), (new_w, new_h), interpolation=cv2.INTER_AREA) > 0.999
        res = w * res / new_w  # ≈ map_res_m; the map keeps its extent
    geomap = GeoMap(
        image, valid, epsg=epsg, west_utm=west_utm, north_utm=north_utm, res_m_per_px=res
    )
    return geomap, info


def split_counts(routes: int) -> dict[str, int]:
    """Routes per split for a total: one seen-test and one unseen-test route per six (at least one
    each from three routes on), the rest train; e.g. 6 → 4 / 1 / 1, 2 → 1 train / 1 unseen."""
    if routes < 1:
        raise ValueError(f"routes must be at least 1, got {routes}")
    if routes == 1:
        return {"train": 1, "seen_test": 0, "unseen_test": 0}
    if routes == 2:
        return {"train": 1, "seen_test": 0, "unseen_test": 1}
    extra = max(1, round(routes / 6))
    return {"train": routes - 2 * extra, "seen_test": extra, "unseen_test": extra}


# ----------------------------------------------------------------------------------------- routes


@dataclass(frozen=True)
class RouteStats:
    """What world.yaml records about a route.

    Attributes:
        name, split: the route and its split.
        length_m, frames, duration_s, mean_speed_mps: of the drive.
        dead_reckoning_drift_frac: final dead-reckoning error over the distance driven.
        object_frac_in_view: mean share of the valid depth pixels (≤ max depth) on raised objects.
        frames_sha256: hash of every frame's stamps, images, poses and GPS (determinism check).
        appearance: the route's `Appearance` as data.
    """

    name: str
    split: str
    length_m: float
    frames: int
    duration_s: float
    mean_speed_mps: float
    dead_reckoning_drift_frac: float
    frames_sha256: str
    appearance: dict[str, Any] = field(default_factory=dict)


class DrapeRouteLog:
    """A `Log` rendering a draped route's frames on demand (frame i is the same whatever the order).

    Args:
        renderer: the renderer with the route's appearance.
        geomap: the map (for map-local → UTM).
        route: the route.
        odom_pose: (F, 3) float64 odometry poses. gps_xy_utm: (F, 2) float64 fixes. gps_cov: (2, 2).
        seed: the seed (frame noise streams `drape/<route>/frame/<i>`).
        start_time_s: stamp of frame 0.
        metadata: the log's metadata (the bag's sidecar).
    """

    def __init__(
        self,
        renderer: DrapeRenderer,
        geomap: GeoMap,
        route: DrapeRoute,
        odom_pose: np.ndarray,
        gps_xy_utm: np.ndarray,
        gps_cov: np.ndarray,
        seed: int,
        start_time_s: float,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self._renderer = renderer
        self._route = route
        self._odom = odom_pose
        self._gps = gps_xy_utm
        self._gps_cov = gps_cov
        self._seed = seed
        self._epsg = geomap.epsg
        self._gt_utm = route.pose_local.copy()
        self._gt_utm[:, :2] = geomap.local_to_utm(route.pose_local[:, :2])
        self.timestamps_s = start_time_s + route.t_s
        self.metadata = dict(metadata or {})

    def __len__(self) -> int:
        return len(self._route.t_s)

    def __getitem__(self, index: int) -> Frame:
        index = frame_index(index, len(self), self._route.name)
        rng = stream_rng(self._seed, f"drape/{self._route.name}/frame/{index}")
        gps = GpsFix(self._gps[index].copy(), self._gps_cov.copy(), self._epsg)
        return render_frame(self._renderer, self._route.pose_local[index], rng, index=index,
                            timestamp_s=float(self.timestamps_s[index]), odom_pose=self._odom[index],
                            gt_pose_utm=self._gt_utm[index], gps=gps)


def _frame_digest(digest: Any, frame: Frame) -> None:
    digest.update(np.float64(frame.timestamp_s).tobytes())
    digest.update(np.ascontiguousarray(frame.rgb).tobytes())
    digest.update(np.ascontiguousarray(frame.depth_m).tobytes())
    digest.update(np.asarray(frame.odom_pose, np.float64).tobytes())
    digest.update(np.asarray(frame.gt_pose_utm, np.float64).tobytes())
    digest.update(np.asarray(frame.gps.xy_utm, np.float64).tobytes())


@dataclass(frozen=True)
class _RouteJob:
    log: DrapeRouteLog
    bag: Path
    jpeg_quality: int
    epsg: int


def _write_route(job: _RouteJob, report=None) -> str:
    from bevpf_core.data.rosbag_writer import write_bag

    digest = hashlib.sha256()
    log = job.log

    def frames() -> Iterator[Frame]:
        for i in range(len(log)):
            frame = log[i]
            _frame_digest(digest, frame)
            yield frame
            if report is not None:
                report(1)

    write_bag(
        frames(),
        job.bag,
        rgb_format="jpeg",
        depth_format="compressedDepth",
        utm_epsg=job.epsg,
        metadata=log.metadata,
        jpeg_quality=job.jpeg_quality,
        progress=False,
    )
    return digest.hexdigest()


def _worker(job: _RouteJob) -> str:
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    return _write_route(job)


def _render_all(jobs: list[_RouteJob], workers: int, progress: bool) -> list[str]:
    total = sum(len(j.log) for j in jobs)
    bar = tqdm(total=total, desc="rendering routes", unit="frame", disable=not progress)
    try:
        if workers <= 1 or len(jobs) <= 1:
            with single_threaded():
                return [_write_route(job, bar.update) for job in jobs]
        ctx = multiprocessing.get_context("spawn")  # no fork after torch/OpenMP started
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            order = sorted(range(len(jobs)), key=lambda i: -len(jobs[i].log))
            futures = {i: pool.submit(_worker, jobs[i]) for i in order}
            digests = {}
            for i in order:
                digests[i] = futures[i].result()
                bar.update(len(jobs[i].log))
            return [digests[i] for i in range(len(jobs))]
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class DrapeResult:
    """What `drape_world` wrote.

    Attributes:
        out_dir: the dataset folder.
        dataset: the manifest written to `dataset.yaml`.
        geomap: the map (as written to `map.tif`).
        heights: the heights the frames were rendered from.
        routes: the routes.
        stats: per-route statistics (also in `world.yaml`).
        margin_m: the edge margin the routes kept.
    """

    out_dir: Path
    dataset: DatasetSpec
    geomap: GeoMap
    heights: HeightModel
    routes: list[DrapeRoute]
    stats: list[RouteStats]
    margin_m: float


def _depth_colour(depth: np.ndarray, max_m: float) -> np.ndarray:
    d = np.clip(depth / max_m, 0.0, 1.0)
    rgb = cv2.applyColorMap((255 * (1.0 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[depth <= 0] = 0
    return rgb


def write_contact_sheet(
    path: Path,
    geomap: GeoMap,
    heights: HeightModel,
    grid: PlanGrid,
    routes: list[DrapeRoute],
    renderers: list[DrapeRenderer],
    count: int = 6,
) -> Path:
    """The map with the routes (by split) and regions, the object heights, and sample RGB + depth frames.

    Args:
        path: the PNG to write. geomap, heights: the map and its heights. grid: the planning grid.
        routes: the routes; renderers: one per route (its appearance). count: sample frames.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    colours = {"train": "#1f77b4", "seen_test": "#ff7f0e", "unseen_test": "#d62728"}
    h, w = geomap.shape
    half_w, half_h = w * geomap.res_m_per_px / 2, h * geomap.res_m_per_px / 2
    extent = (-half_w, half_w, -half_h, half_h)
    scale = min(1.0, 1400 / max(h, w))
    photo = geomap.full_raster()[0]
    small = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else photo
    obj = cv2.resize(heights.object_m, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_AREA)
    samples = []
    fractions = (0.3, 0.65, 0.15, 0.5, 0.85, 0.4)
    for k in range(count):
        ri = k % len(routes)
        fi = int(fractions[(k // len(routes)) % len(fractions)] * (len(routes[ri].t_s) - 1))
        samples.append((ri, fi))
    cols = 3
    rows_s = (count + cols - 1) // cols
    fig = Figure(figsize=(16, 7.2 + 2.2 * rows_s), dpi=100)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2 + rows_s, 2 * cols, height_ratios=[3.2, 0.0001] + [1.0] * rows_s)
    ax_map = fig.add_subplot(gs[0, :cols])
    ax_h = fig.add_subplot(gs[0, cols:])
    ax_map.imshow(small, extent=extent)
    ax_h.imshow(small, extent=extent)
    im = ax_h.imshow(np.ma.masked_less(obj, 0.3), extent=extent, cmap="viridis", vmin=0, vmax=max(2.0, float(obj.max())), alpha=0.85)
    fig.colorbar(im, ax=ax_h, fraction=0.035, label="object height (m)")
    gx = -grid.half_size_m[0] + (np.arange(grid.region.shape[1]) + 0.5) * grid.res_m
    gy = grid.half_size_m[1] - (np.arange(grid.region.shape[0]) + 0.5) * grid.res_m
    for ax in (ax_map, ax_h):
        ax.contour(gx, gy, (grid.region == REGION_TRAIN).astype(float), levels=[0.5], colors=["#9ecae1"], linewidths=0.8)
        ax.contour(gx, gy, (grid.region == REGION_UNSEEN).astype(float), levels=[0.5], colors=["#fcbba1"], linewidths=0.8)
        for r in routes:
            ax.plot(r.path_xy[:, 0], r.path_xy[:, 1], color=colours.get(r.split, "w"), lw=1.6)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("east (m, map-local)")
    for r in routes:
        ax_map.annotate(r.name[-2:], r.path_xy[0], color="w", fontsize=7, weight="bold")
    ax_map.set_title(
        "routes: " + ", ".join(f"{s} ({sum(r.split == s for r in routes)})" for s in colours) + f"; EPSG:{geomap.epsg}",
        fontsize=9,
    )
    ax_h.set_title(f"raised objects ({heights.source}); {100 * float((heights.object_m > 0.3).mean()):.1f} % of the map", fontsize=9)
    with single_threaded():
        for k, (ri, fi) in enumerate(samples):
            pose = routes[ri].pose_local[fi]
            rgb, depth = renderers[ri].render(pose, None)
            ax = fig.add_subplot(gs[2 + k // cols, 2 * (k % cols)])
            ax.imshow(rgb)
            ax.set_title(f"{routes[ri].name} ({routes[ri].split}) frame {fi}", fontsize=8)
            ax.axis("off")
            ax = fig.add_subplot(gs[2 + k // cols, 2 * (k % cols) + 1])
            ax.imshow(_depth_colour(depth, renderers[ri].camera.max_depth_m))
            ax.set_title("depth 0–60 m (black: none)", fontsize=8)
            ax.axis("off")
            ax_map.plot(*pose[:2], marker="o", ms=5, color="yellow", mec="k")
            ax_map.annotate(str(k + 1), pose[:2], color="yellow", fontsize=8, xytext=(3, 3), textcoords="offset points")
            ax_map.arrow(pose[0], pose[1], 25 * np.cos(pose[2]), 25 * np.sin(pose[2]), color="yellow", width=2.0)
    fig.tight_layout()
    fig.savefig(path)
    return path


def drape_world(
    map_path: Path | str,
    out_dir: Path | str,
    *,
    height_path: Path | str | None = None,
    height_kind: str = "chm",
    height_scale: float = 1.0,
    crs: str | None = None,
    res_m: float | None = None,
    anchor: str | None = None,
    map_res_m: float = 0.3,
    routes: int = 6,
    route_length_m: float = 400.0,
    margin_m: float = 60.0,
    seed: int = 0,
    workers: int = 1,
    camera: CameraConfig | None = None,
    photo: PhotoHeightConfig | None = None,
    drive: DriveConfig | None = None,
    odometry: OdometryConfig | None = None,
    gps: GpsConfig | None = None,
    name: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> DrapeResult:
    """Render a dataset of ground drives from a real aerial photo (see the module docstring).

    Args:
        map_path: the photo (see `load_photo` for the kinds of input).
        out_dir: the dataset folder to write.
        height_path: a height raster (CHM, DSM or terrain, `height_kind`), or None: flat terrain and
            vegetation estimated from the photo.
        height_kind: "chm", "dsm" or "terrain" (`heights.HeightKind`).
        height_scale: metres per unit of the height raster.
        crs, res_m, anchor, map_res_m: see `load_photo`.
        routes: number of routes (split by `split_counts`).
        route_length_m: length of each route (±10 %).
        margin_m: routes keep this distance from the map's edge; on a map whose shorter side is
            less than 1/0.3 of it, the margin shrinks to 30 % of that side (recorded in world.yaml).
        seed: the seed; the output depends on nothing else (and the inputs).
        workers: processes rendering routes in parallel (1: in this process).
        camera, photo, drive, odometry, gps: parameters (defaults: the synthetic worlds' camera,
            `PhotoHeightConfig()`, `DEFAULT_DRIVE`, `OdometryConfig()`, `GpsConfig()`).
        name: the dataset's name (default: the photo's file stem).
        progress: progress bars.
        overwrite: replace a dataset in `out_dir` (only the files a dataset consists of).

    Returns:
        The `DrapeResult`.

    Raises:
        FileNotFoundError: the photo or the height raster does not exist.
        FileExistsError: `out_dir` holds a dataset and `overwrite` is False.
        ValueError: bad input (see `load_photo`, `estimate_heights`), or a map too small for the
            routes asked; the message names the file and what is wrong. Checked before `out_dir`
            is touched.
    """
    map_path = Path(map_path)
    out_dir = Path(out_dir)
    camera_cfg = camera or CameraConfig()
    drive = drive or DEFAULT_DRIVE
    odometry = odometry or OdometryConfig()
    gps = gps or GpsConfig()
    photo = photo or PhotoHeightConfig()
    if height_kind not in HEIGHT_KINDS:
        raise ValueError(f"height kind {height_kind!r}: expected one of {', '.join(HEIGHT_KINDS)}")
    if height_path is not None and not Path(height_path).is_file():
        raise FileNotFoundError(f"height raster {height_path} does not exist")
    if route_length_m <= 0:
        raise ValueError(f"route length must be positive, got {route_length_m} m")
    counts = split_counts(routes)
    steps = tqdm(total=4, desc="drape", unit="step", disable=not progress)
    steps.set_postfix_str("photo")
    geomap, info = load_photo(map_path, crs=crs, res_m=res_m, anchor=anchor, map_res_m=map_res_m)
    h, w = geomap.shape
    res = geomap.res_m_per_px
    short_side = min(h, w) * res
    margin = float(min(margin_m, _MIN_MARGIN_FRAC * short_side))
    steps.update()
    steps.set_postfix_str("heights")
    heights = estimate_heights(
        geomap,
        height_path=height_path,
        height_kind=height_kind,  # type: ignore[arg-type]
        height_scale=height_scale,
        photo=photo,
        rng=stream_rng(seed, "drape/heights"),
    )
    steps.update()
    steps.set_postfix_str("routes")
    grid = make_plan_grid(geomap.full_raster()[1], heights.object_m, res, stream_rng(seed, "drape/regions"), margin_m=margin)
    planned = plan_routes(grid, counts, route_length_m, drive, camera_cfg.rate_hz, seed, map_name=str(map_path))
    cam = Camera.of(camera_cfg)
    base = DrapeRenderer(geomap, heights, cam, Appearance())
    sensors = []
    for route in planned:
        odom, errors, drift = simulate_odometry(route.pose_local, odometry, stream_rng(seed, f"drape/{route.name}/odometry"))
        gt_xy_utm = geomap.local_to_utm(route.pose_local[:, :2])
        fixes, cov = simulate_gps(gt_xy_utm, route.t_s, gps, stream_rng(seed, f"drape/{route.name}/gps"))
        sensors.append((odom, errors, drift, fixes, cov))
    steps.update()

    prepare_out_dir(out_dir, _OUTPUTS, overwrite, what="a dataset", how_to_overwrite="pass --overwrite")
    geomap.save(out_dir / MAP_NAME) if not geomap.full_raster()[1].all() else _save_rgb(geomap, out_dir / MAP_NAME)
    (out_dir / BAGS_DIR).mkdir()
    dataset_name = name or map_path.stem
    renderers, jobs = [], []
    for i, (route, (odom, _, _, fixes, cov)) in enumerate(zip(planned, sensors, strict=True)):
        appearance = Appearance.draw(stream_rng(seed, f"drape/{route.name}/appearance"))
        renderer = base.with_appearance(appearance)
        renderers.append(renderer)
        metadata = {
            "world": dataset_name,
            "generator": "bevpf world drape",
            "seed": seed,
            "route": route.name,
            "split": route.split,
            "map_path": os.path.join("..", MAP_NAME),
            "utm_epsg": geomap.epsg,
            "length_m": round(route.length_m, 3),
        }
        log = DrapeRouteLog(renderer, geomap, route, odom, fixes, cov, seed, START_TIME_S + 3600.0 * i, metadata)
        jobs.append(_RouteJob(log, out_dir / BAGS_DIR / route.name, camera_cfg.jpeg_quality, geomap.epsg))
    steps.set_postfix_str("ground frames")
    digests = _render_all(jobs, workers, progress)
    steps.update()
    steps.close()
    write_contact_sheet(out_dir / CONTACT_SHEET_NAME, geomap, heights, grid, planned, renderers)

    stats = [
        RouteStats(
            name=route.name,
            split=route.split,
            length_m=round(route.length_m, 3),
            frames=len(route.t_s),
            duration_s=round(route.duration_s, 3),
            mean_speed_mps=round(route.length_m / max(route.duration_s, 1e-9), 3),
            dead_reckoning_drift_frac=round(float(drift), 5),
            frames_sha256=digest,
            appearance=renderer.appearance.as_dict(),
        )
        for route, (_, _, drift, _, _), digest, renderer in zip(planned, sensors, digests, renderers, strict=True)
    ]
    spec = DatasetSpec(
        name=dataset_name,
        description=f"ground drives rendered by `bevpf world drape` from {map_path.name} (seed {seed})",
        maps={"map": MapSpec(path=MAP_NAME, description=f"{map_path.name} as a UTM GeoTIFF")},
        recordings=[
            RecordingSpec(name=r.name, path=f"{BAGS_DIR}/{r.name}", map="map", split=r.split, source="default")
            for r in planned
        ],
        provenance=WORLD_NAME,
    )
    spec.save(out_dir / DATASET_NAME)
    west, south, east, north = geomap.bounds_utm
    world = {
        "format_version": FORMAT_VERSION,
        "generator": "bevpf world drape",
        "seed": int(seed),
        "input": {
            "map": str(map_path),
            "map_sha256": _sha256(map_path),
            **{k: v for k, v in info.items()},
            "height": None if height_path is None else str(height_path),
            "height_sha256": None if height_path is None else _sha256(Path(height_path)),
            "height_kind": height_kind if height_path is not None else None,
            "height_scale": float(height_scale),
        },
        "parameters": {
            "map_res_m": float(map_res_m),
            "routes": int(routes),
            "split_counts": counts,
            "route_length_m": float(route_length_m),
            "margin_m_asked": float(margin_m),
            "margin_m": round(margin, 3),
            "photo_heights": photo.model_dump(mode="json"),
            "camera": camera_cfg.model_dump(mode="json"),
            "drive": drive.model_dump(mode="json"),
            "odometry": odometry.model_dump(mode="json"),
            "gps": gps.model_dump(mode="json"),
        },
        "map": {
            "path": MAP_NAME,
            "epsg": int(geomap.epsg),
            "bounds_utm": [round(v, 3) for v in (west, south, east, north)],
            "res_m_per_px": round(float(res), 6),
            "width_px": int(w),
            "height_px": int(h),
        },
        "heights": {
            "source": heights.source,
            "object_frac": round(float((heights.object_m > 0.3).mean()), 4),
            "object_max_m": round(float(heights.object_m.max()), 3),
            "terrain_relief_m": round(float(heights.terrain_m.max()), 3),
        },
        "regions": {
            "split_normal": [round(float(v), 6) for v in grid.split_normal],
            "split_offset_m": round(grid.split_offset_m, 3),
            "free_area_ha": round(float(grid.free.sum()) * grid.res_m**2 / 1e4, 3),
        },
        "camera_K": np.round(cam.K, 9).tolist(),
        "T_robot_camera": (np.round(cam.T_robot_camera, 12) + 0.0).tolist(),
        "routes": [
            {k: v for k, v in s.__dict__.items()} for s in stats
        ],
        "contact_sheet": CONTACT_SHEET_NAME,
    }
    (out_dir / WORLD_NAME).write_text(yaml.safe_dump(world, sort_keys=False, allow_unicode=True))
    return DrapeResult(out_dir, spec, geomap, heights, planned, stats, margin)


def _save_rgb(geomap: GeoMap, path: Path) -> Path:
    """Write a map with no invalid pixel as RGB (no alpha band)."""
    from bevpf_core.geo.geotiff import save_geotiff

    west, _, _, north = geomap.bounds_utm
    return save_geotiff(path, geomap.full_raster()[0], None, geomap.epsg, west, north, geomap.res_m_per_px)
