"""Generate a synthetic world on disk: orthophoto GeoTIFF, one ROS 2 mcap bag per route, a dataset, contact sheet.

`generate_world(preset_or_config, seed, out_dir)` is the library entry point (the `bevpf world
generate` command calls it). Everything is deterministic in (config, seed): two generations give
identical records, including each route's `frames_sha256` over the rendered frames.

A world is a dataset (`bevpf_core.data.dataset`): every reader (training, evaluation, the console)
reads `dataset.yaml`; `world.yaml` is the generator's own record of what made the world, kept beside
it and never required by a reader.

Layout of `out_dir`:
    dataset.yaml           the dataset manifest: the map and one recording per route, with its split
    world.yaml             the `WorldRecord` (parameters, per-route statistics; paths relative to `out_dir`)
    aerial.tif             the orthophoto (RGB GeoTIFF, UTM, north-up)
    bags/route_NN/         one ROS 2 mcap bag per route (`rosbag_writer.write_bag`)
    bags/route_NN.yaml     its sidecar; metadata `map_path` is relative to the sidecar's folder
    contact_sheet.png      the map with the routes by split and sample ground frames
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import queue
import shutil
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict
from tqdm import tqdm

from bevpf_core.data.dataset import DATASET_NAME, DatasetSpec, MapSpec, RecordingSpec
from bevpf_core.data.frame import Frame, GpsFix
from bevpf_core.data.world.aerial import Orthophoto, render_orthophoto
from bevpf_core.data.world.assets import WorldAssets, prepare_world
from bevpf_core.data.world.contact_sheet import write_contact_sheet
from bevpf_core.data.world.presets import WorldConfig, preset
from bevpf_core.data.world.raster import sample_nearest, stream_rng
from bevpf_core.data.world.render import Camera, GroundRenderer, single_threaded
from bevpf_core.data.world.routes import Route, Split, plan_routes
from bevpf_core.data.world.scene import World
from bevpf_core.data.world.sensors import simulate_gps, simulate_odometry
from bevpf_core.data.world.trails import REGION_NONE, REGION_TRAIN, REGION_UNSEEN

__all__ = [
    "WORLD_RECORD_NAME",
    "WorldRecord",
    "RouteLog",
    "RouteSensors",
    "canopy_share_on_trails",
    "frame_digest",
    "generate_world",
    "load_world_record",
    "prepare_out_dir",
    "route_sensors",
    "world_dataset",
]

WORLD_RECORD_NAME = "world.yaml"
MAP_NAME = "aerial.tif"
BAGS_DIR = "bags"
CONTACT_SHEET_NAME = "contact_sheet.png"
FORMAT_VERSION = 1
GENERATOR = "bevpf world generate"
START_TIME_S = 1_692_090_000.0
"""Stamp of the first route's first frame (15 Aug 2023, 09:00 UTC); route i starts i hours later."""
_OUTPUTS = (DATASET_NAME, WORLD_RECORD_NAME, MAP_NAME, BAGS_DIR, CONTACT_SHEET_NAME)


# --------------------------------------------------------------------------------------- world record


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class MapEntry(_Record):
    """The orthophoto."""

    path: str
    """GeoTIFF, relative to the manifest's folder."""
    epsg: int
    """Its WGS 84 UTM zone."""
    west_utm: float
    """Easting of its west edge."""
    north_utm: float
    """Northing of its north edge."""
    res_m_per_px: float
    """Pixel size."""
    width_px: int
    height_px: int


class CameraEntry(_Record):
    """The onboard camera, as written to the bags."""

    width_px: int
    height_px: int
    K: list[list[float]]
    """3×3 intrinsics (pixel centres at integer coordinates)."""
    T_robot_camera: list[list[float]]
    """4×4 extrinsic, optical frame → robot frame."""
    rate_hz: float
    max_depth_m: float
    """Depth beyond this range is 0 (invalid)."""


class OdometryEntry(_Record):
    """The odometry error parameters drawn for a route (see `sensors`)."""

    scale: float
    yaw_scale: float
    drift_rad_per_m: float


class RouteEntry(_Record):
    """One route and its bag."""

    name: str
    split: Split
    bag: str
    """ROS 2 mcap bag directory, relative to the manifest's folder."""
    length_m: float
    """Length of the driven path."""
    frames: int
    duration_s: float
    mean_speed_mps: float
    start_time_s: float
    """Stamp of the first frame."""
    dead_reckoning_drift_frac: float
    """Final dead-reckoning position error over the distance driven."""
    odometry: OdometryEntry
    canopy_frac: float
    """Share of the route's frames taken under a tree crown (per the orthophoto)."""
    trails: list[int]
    """Trail indices driven, in order."""
    frames_sha256: str
    """SHA-256 over every frame's stamp, RGB, depth, odometry, ground truth and GPS (as rendered)."""


class WorldRecord(_Record):
    """What `generate_world` wrote, with the parameters that made it (provenance; readers use `dataset.yaml`)."""

    format_version: int
    generator: str = GENERATOR
    """What wrote the world (tools tell synthetic worlds from real data by it)."""
    name: str
    """The world config's name (the preset)."""
    seed: int
    epsg: int
    map: MapEntry
    camera: CameraEntry
    canopy_trail_frac: float
    """Share of trail pixels of the orthophoto hidden under tree crowns."""
    trail_count: int
    trail_length_m: float
    trails_by_region: dict[str, int]
    """Number of trails in the train region, the unseen region and joining the two ('none')."""
    contact_sheet: str
    routes: list[RouteEntry]
    config: WorldConfig
    """The full world parameters."""

    def save(self, path: Path | str) -> Path:
        """Write the record as YAML (deterministic: same record, same bytes)."""
        path = Path(path)
        path.write_text(yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False, allow_unicode=True))
        return path

    def routes_in(self, split: Split) -> list[RouteEntry]:
        return [r for r in self.routes if r.split == split]


def load_world_record(path: Path | str) -> WorldRecord:
    """Read a world's `world.yaml` (or the one in a world folder).

    Raises:
        FileNotFoundError: no record there.
        ValueError: the file is not a valid world record (the message names the file and the field).
    """
    path = Path(path)
    if path.is_dir():
        path = path / WORLD_RECORD_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no world record at {path}")
    try:
        data = yaml.safe_load(path.read_text())
        return WorldRecord.model_validate(data)
    except (yaml.YAMLError, ValueError) as exc:
        raise ValueError(f"{path}: not a valid world record: {exc}") from exc


def canopy_share_on_trails(world: World, canopy: np.ndarray) -> float:
    """Share of trail pixels (inside a trail's width) that a crown hides in the orthophoto."""
    on_trail = world.cover.trail_dist < world.cover.trail_half_width
    return float(canopy[on_trail].mean()) if on_trail.any() else 0.0


# ------------------------------------------------------------------------------------------ route logs


@dataclass(frozen=True)
class RouteSensors:
    """The simulated sensors of a route.

    Attributes:
        odom_pose: (F, 3) float64 odometry poses.
        gps_xy_utm: (F, 2) float64 GPS fixes.
        gps_cov_xy_m2: (2, 2) float64 covariance of every fix.
        drift_frac: dead-reckoning drift of the odometry.
        odometry: the drawn odometry errors.
    """

    odom_pose: np.ndarray
    gps_xy_utm: np.ndarray
    gps_cov_xy_m2: np.ndarray
    drift_frac: float
    odometry: OdometryEntry


def route_sensors(world: World, route: Route) -> RouteSensors:
    """Odometry and GPS of `route` (deterministic in the world's seed and the route's name)."""
    config = world.config
    odom, errors, drift = simulate_odometry(
        route.pose_local, config.odometry, stream_rng(world.seed, f"{route.name}/odometry")
    )
    gt_utm = world.to_utm(route.pose_local)
    fixes, cov = simulate_gps(gt_utm[:, :2], route.t_s, config.gps, stream_rng(world.seed, f"{route.name}/gps"))
    entry = OdometryEntry(scale=errors.scale, yaw_scale=errors.yaw_scale, drift_rad_per_m=errors.drift_rad_per_m)
    return RouteSensors(odom, fixes, cov, drift, entry)


class RouteLog:
    """A `Log` that renders a route's frames on demand (random access, nothing held in memory).

    Frame i is the same whatever the order of access: its sensor noise draws from the stream
    `<route>/frame/<i>`.

    Args:
        assets: the world, prepared for rendering.
        route: the route.
        sensors: its odometry and GPS (`route_sensors`).
        start_time_s: stamp of frame 0.
        metadata: the log's metadata (written to the bag's sidecar).
        renderer: a renderer to reuse (default: a new one for the world's camera).
    """

    def __init__(
        self,
        assets: WorldAssets,
        route: Route,
        sensors: RouteSensors,
        start_time_s: float,
        metadata: dict[str, Any] | None = None,
        renderer: GroundRenderer | None = None,
    ) -> None:
        self._assets = assets
        self._route = route
        self._sensors = sensors
        self._renderer = assets.renderer() if renderer is None else renderer
        self._gt_utm = assets.world.to_utm(route.pose_local)
        self.timestamps_s = start_time_s + route.t_s
        self.metadata = dict(metadata or {})

    def __len__(self) -> int:
        return len(self._route.t_s)

    def __getitem__(self, index: int) -> Frame:
        index = frame_index(index, len(self), self._route.name)
        world = self._assets.world
        rng = stream_rng(world.seed, f"{self._route.name}/frame/{index}")
        gps = GpsFix(self._sensors.gps_xy_utm[index].copy(), self._sensors.gps_cov_xy_m2.copy(), world.config.epsg)
        return render_frame(self._renderer, self._route.pose_local[index], rng, index=index,
                            timestamp_s=float(self.timestamps_s[index]), odom_pose=self._sensors.odom_pose[index],
                            gt_pose_utm=self._gt_utm[index], gps=gps)


def frame_index(index: int, n: int, name: str) -> int:
    """`index` of a log of `n` frames as 0 … n − 1 (negative indices count from the end).

    Raises:
        IndexError: out of range (the message names the log).
    """
    if not -n <= index < n:
        raise IndexError(f"{name}: frame {index} out of range (0..{n - 1})")
    return index % n


def render_frame(
    renderer: Any,
    pose_local: np.ndarray,
    rng: np.random.Generator,
    *,
    index: int,
    timestamp_s: float,
    odom_pose: np.ndarray,
    gt_pose_utm: np.ndarray,
    gps: GpsFix | None,
) -> Frame:
    """One `Frame` rendered by a ground renderer (any with `render(pose_local, rng) -> (rgb, depth)`
    and `camera`) at map-local pose (3,), with its odometry, ground truth (UTM) and GPS."""
    rgb, depth = renderer.render(pose_local, rng)
    cam = renderer.camera
    return Frame(
        timestamp_s=timestamp_s,
        rgb=rgb,
        depth_m=depth,
        K=cam.K.copy(),
        T_robot_camera=cam.T_robot_camera.copy(),
        odom_pose=np.array(odom_pose, copy=True),
        gt_pose_utm=np.array(gt_pose_utm, copy=True),
        gps=gps,
        index=index,
    )


def frame_digest(digest: Any, frame: Frame) -> None:
    """Feed one frame's content into a hashlib digest (stamp, images, poses, GPS)."""
    digest.update(np.float64(frame.timestamp_s).tobytes())
    digest.update(np.ascontiguousarray(frame.rgb).tobytes())
    digest.update(np.ascontiguousarray(frame.depth_m).tobytes())
    digest.update(np.asarray(frame.odom_pose, np.float64).tobytes())
    if frame.gt_pose_utm is not None:
        digest.update(np.asarray(frame.gt_pose_utm, np.float64).tobytes())
    if frame.gps is not None:
        digest.update(np.asarray(frame.gps.xy_utm, np.float64).tobytes())


# ------------------------------------------------------------------------------------------ rendering


@dataclass(frozen=True)
class _RouteJob:
    assets: WorldAssets
    route: Route
    sensors: RouteSensors
    start_time_s: float
    bag: Path
    metadata: dict[str, Any]
    jpeg_quality: int


def _write_route(job: _RouteJob, report: Callable[[int], None] | None) -> str:
    """Render a route into its bag, streaming frames; returns the frames' SHA-256."""
    from bevpf_core.data.rosbag_writer import write_bag

    log = RouteLog(job.assets, job.route, job.sensors, job.start_time_s, job.metadata)
    digest = hashlib.sha256()

    def frames() -> Iterator[Frame]:
        pending = 0
        for i in range(len(log)):
            frame = log[i]
            frame_digest(digest, frame)
            yield frame
            pending += 1
            if report is not None and (pending == 8 or i == len(log) - 1):
                report(pending)
                pending = 0

    write_bag(
        frames(),
        job.bag,
        rgb_format="jpeg",
        depth_format="compressedDepth",
        utm_epsg=job.assets.world.config.epsg,
        metadata=job.metadata,
        jpeg_quality=job.jpeg_quality,
        progress=False,
    )
    return digest.hexdigest()


def _worker(job: _RouteJob, progress_queue: Any) -> str:
    # One worker process per core: keep each single-threaded (torch's threads only contend here).
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    return _write_route(job, progress_queue.put if progress_queue is not None else None)


def _render_all(jobs: list[_RouteJob], workers: int, progress: bool) -> list[str]:
    total = sum(len(job.route.t_s) for job in jobs)
    bar = tqdm(total=total, desc="rendering routes", unit="frame", disable=not progress)
    try:
        if workers <= 1:
            with single_threaded():
                return [_write_route(job, bar.update) for job in jobs]
        ctx = multiprocessing.get_context("spawn")  # no fork after torch/OpenMP started
        with ctx.Manager() as manager, ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            progress_queue = manager.Queue()
            # Longest routes first, so the workers finish together.
            order = sorted(range(len(jobs)), key=lambda i: -len(jobs[i].route.t_s))
            futures = {i: pool.submit(_worker, jobs[i], progress_queue) for i in order}
            while not all(f.done() for f in futures.values()):
                try:
                    bar.update(progress_queue.get(timeout=0.5))
                except queue.Empty:
                    pass
                failed = [f for f in futures.values() if f.done() and f.exception() is not None]
                if failed:
                    for f in futures.values():
                        f.cancel()
                    raise failed[0].exception()  # type: ignore[misc]
            while not progress_queue.empty():
                bar.update(progress_queue.get())
            return [futures[i].result() for i in range(len(jobs))]
    finally:
        bar.close()


# ----------------------------------------------------------------------------------------- generation


def _clean(matrix: np.ndarray) -> list[list[float]]:
    """A matrix as YAML-friendly lists: rounded to 12 decimals, without negative zeros."""
    return (np.round(matrix, 12) + 0.0).tolist()


def prepare_out_dir(out_dir: Path, outputs: Sequence[str], overwrite: bool, *, what: str = "a world",
                    how_to_overwrite: str = "pass overwrite=True") -> None:
    """Make `out_dir` (a folder) ready for a generator's `outputs` (names in it): created if missing,
    and the outputs there already removed when `overwrite`.

    Raises:
        FileExistsError: `out_dir` is a file, or holds some of `outputs` and not `overwrite` (the message
            says it holds `what` and `how_to_overwrite`).
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    present = [name for name in outputs if (out_dir / name).exists()]
    if present and not overwrite:
        raise FileExistsError(f"{out_dir} already holds {what} ({', '.join(present)}); {how_to_overwrite}")
    for name in present:
        target = out_dir / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()


def generate_world(
    preset_or_config: str | WorldConfig,
    seed: int,
    out_dir: Path | str,
    workers: int = 2,
    progress: bool = True,
    overwrite: bool = False,
    routes: Sequence[str] | None = None,
) -> WorldRecord:
    """Generate a world and write it to `out_dir` (see the module docstring for the layout).

    Args:
        preset_or_config: a preset name (`demo`, `small`, `canopy`) or a `WorldConfig`.
        seed: the seed; the output depends on nothing else.
        out_dir: the folder to write (created if needed).
        workers: processes rendering routes in parallel (1: in this process).
        progress: show progress bars.
        overwrite: replace a world already in `out_dir` (only the files a world consists of are
            removed); otherwise such a folder is an error.
        routes: names of the routes to render (e.g. ``["route_06"]``); None: all of them. Every route
            is still planned, so a route written alone is the same (name, stamps, frames and
            `frames_sha256`) as in the whole world; the dataset, the record and the contact sheet
            list only the routes written.

    Returns:
        The world record, written to `out_dir/world.yaml` beside the dataset `out_dir/dataset.yaml`.

    Raises:
        FileExistsError: `out_dir` holds a world and `overwrite` is False.
        ValueError: the config cannot make a world (too small for its trails or routes), or `routes`
            names a route the world does not have (checked before any file is written).
    """
    from bevpf_core.geo.geotiff import save_geotiff

    config = preset(preset_or_config) if isinstance(preset_or_config, str) else preset_or_config
    out_dir = Path(out_dir)
    if routes is not None and (isinstance(routes, str) or not routes):
        raise ValueError(f"routes: expected a non-empty list of route names (e.g. ['route_06']), got {routes!r}")
    prepare_out_dir(out_dir, _OUTPUTS, overwrite)
    steps = tqdm(total=5, desc="world", unit="step", disable=not progress)

    steps.set_postfix_str("terrain, trails, cover")
    assets, top_view = prepare_world(config, seed)
    world = assets.world
    # Plan every route (each draws from its own stream), so a route keeps its name, stamps and
    # frames whichever subset is written; check the names before anything is written.
    planned = plan_routes(world.trails, config.drive, config.camera.rate_hz, seed)
    selected = list(range(len(planned)))
    if routes is not None:
        by_name = {r.name: i for i, r in enumerate(planned)}
        unknown = [name for name in routes if name not in by_name]
        if unknown:
            raise ValueError(
                f"routes: {', '.join(map(repr, unknown))} not in the {config.name!r} world "
                f"(its routes: {', '.join(by_name)})"
            )
        selected = sorted({by_name[name] for name in routes})
    steps.update()
    steps.set_postfix_str("orthophoto")
    ortho: Orthophoto = render_orthophoto(world, assets.textures, top_view)
    del top_view
    save_geotiff(
        out_dir / MAP_NAME,
        ortho.image,
        None,
        config.epsg,
        config.west_utm,
        config.north_utm,
        config.aerial_res_m_per_px,
    )
    canopy_trail = canopy_share_on_trails(world, ortho.canopy)
    steps.update()

    steps.set_postfix_str("routes")
    route_list = [planned[i] for i in selected]
    sensors = [route_sensors(world, r) for r in route_list]
    (out_dir / BAGS_DIR).mkdir()
    jobs = []
    for i, route, sens in zip(selected, route_list, sensors, strict=True):
        metadata = {
            "generator": GENERATOR,
            "world": config.name,
            "seed": seed,
            "route": route.name,
            "split": route.split,
            "map_path": os.path.join("..", MAP_NAME),
            "utm_epsg": config.epsg,
            "length_m": round(route.length_m, 3),
        }
        jobs.append(
            _RouteJob(
                assets,
                route,
                sens,
                START_TIME_S + 3600.0 * i,
                out_dir / BAGS_DIR / route.name,
                metadata,
                config.camera.jpeg_quality,
            )
        )
    steps.update()
    steps.set_postfix_str("ground frames")
    digests = _render_all(jobs, workers, progress)
    steps.update()

    steps.set_postfix_str("contact sheet")
    write_contact_sheet(out_dir / CONTACT_SHEET_NAME, assets, ortho, route_list)
    steps.update()
    steps.close()

    camera = Camera.of(config.camera)
    grid = world.cover.grid
    region_names = {REGION_TRAIN: "train", REGION_UNSEEN: "unseen", REGION_NONE: "none"}
    entries = []
    for job, route, sens, digest in zip(jobs, route_list, sensors, digests, strict=True):
        under = sample_nearest(ortho.canopy, grid, route.pose_local[:, 0], route.pose_local[:, 1])
        entries.append(
            RouteEntry(
                name=route.name,
                split=route.split,
                bag=f"{BAGS_DIR}/{route.name}",
                length_m=round(route.length_m, 3),
                frames=len(route.t_s),
                duration_s=round(route.duration_s, 3),
                mean_speed_mps=round(route.length_m / route.duration_s, 3),
                start_time_s=job.start_time_s,
                dead_reckoning_drift_frac=round(sens.drift_frac, 5),
                odometry=sens.odometry,
                canopy_frac=round(float(under.mean()), 4),
                trails=list(route.trails),
                frames_sha256=digest,
            )
        )
    record = WorldRecord(
        format_version=FORMAT_VERSION,
        name=config.name,
        seed=seed,
        epsg=config.epsg,
        map=MapEntry(
            path=MAP_NAME,
            epsg=config.epsg,
            west_utm=config.west_utm,
            north_utm=config.north_utm,
            res_m_per_px=config.aerial_res_m_per_px,
            width_px=grid.width_px,
            height_px=grid.height_px,
        ),
        camera=CameraEntry(
            width_px=camera.width_px,
            height_px=camera.height_px,
            K=_clean(camera.K),
            T_robot_camera=_clean(camera.T_robot_camera),
            rate_hz=config.camera.rate_hz,
            max_depth_m=camera.max_depth_m,
        ),
        canopy_trail_frac=round(canopy_trail, 4),
        trail_count=len(world.trails.edges),
        trail_length_m=round(float(world.trails.lengths_m.sum()), 1),
        trails_by_region={
            name: int(np.count_nonzero(world.trails.edge_region == region)) for region, name in region_names.items()
        },
        contact_sheet=CONTACT_SHEET_NAME,
        routes=entries,
        config=config,
    )
    record.save(out_dir / WORLD_RECORD_NAME)
    world_dataset(record).save(out_dir / DATASET_NAME)  # written last: its presence marks a complete world
    return record


def world_dataset(record: WorldRecord) -> DatasetSpec:
    """The dataset manifest of a generated world: its orthophoto and one recording per route."""
    return DatasetSpec(
        name=record.name,
        description=f"synthetic world '{record.name}' (seed {record.seed}) written by bevpf world generate",
        maps={"aerial": MapSpec(path=record.map.path)},
        recordings=[
            RecordingSpec(name=r.name, path=r.bag, map="aerial", split=r.split, source="default")
            for r in record.routes
        ],
        provenance=WORLD_RECORD_NAME,
    )
