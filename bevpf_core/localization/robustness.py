"""Robustness experiments on a dataset's routes: global initialisation, and kidnapping with recovery on / off.

* **global-init** (`run_global_init`): for a few start frames s of each route and each K of
  `frame_counts`, search the whole map — or, with `GlobalInitSpec.region_radius_m`, a region — with
  frames s … s+K−1 (`global_init.start_global`, their odometry joining them), seed the particles at
  the modes and run the filter on to frame s + `horizon_frames` − 1. A trial is localised when the
  position error is below `success_m`; the report gives the share localised right after the search
  (frame s+K−1, after that frame's update) and at the horizon, per split and K, with the search's time.
  The region is a GPS-like prior, never centred on the truth: per (route, start) a fix is drawn
  around the true position with σ = radius / 3 per axis, and the region is that fix's 3σ disc
  (`SearchRegion.from_gps`, radius = `region_radius_m`), the same for every K; the truth lies outside
  it in 1.1 % of draws (those trials count as they come out). Region trials encode only the tiles
  they need (`MapFeatureTiles`, kept between trials) and score the filter's spread cloud on wide
  windows of them (`AerialFeatureCache(wide=...)`), as the console does.
* **kidnap** (`run_kidnap`): track from the ground truth for `track_frames` frames, then at frame k
  move every particle `jump_m` metres in a random direction (`ParticleFilterLocalizer.shift_particles`:
  the images cannot be moved, so the filter is put where the robot is not: the same as a robot
  teleported away from where the filter believes it is) and run `recover_within` frames more, with
  recovery on (`RecoveryConfig.action`) and off (the monitor still runs, action "none", to time its
  detection). A trial recovers at the first frame after k from which the error stays below `success_m`
  for `hold_frames` frames; the report gives the recovery rate and the time to recover (frames,
  seconds of the log, wall seconds), per split and arm.

Both experiments are runs of the runner: `runner.build_localizer` builds BEV-Patch-PF (with lost-track
monitoring and recovery, `RecoveringLocalizer`, in the kidnap trials) scoring every particle where it
is — `MapFeatureCache` on the whole map's features, or crops and wide windows of the tiles in region
trials — and a `runner.RunStepper` steps it frame by frame with the log's odometry increments. The
routes are `bevpf eval`'s selection (`evaluate.select_routes`). The files are written by
`robustness_report`; the search-time benchmark is `search_bench`.

Convention: errors in metres / degrees against the bag's ground truth (UTM, no alignment); frame indices
are the log's.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevpf_core.config.schema import BevpfConfig, MapConfig
from bevpf_core.data.dataset import Dataset, DatasetError, RecordingSpec, load_dataset
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.evaluate import select_routes
from bevpf_core.localization.feature_cache import DEFAULT_TILE_CACHE_MB
from bevpf_core.localization.global_init import (
    GlobalInitConfig,
    MapFeatures,
    MapFeatureTiles,
    region_features,
    start_global,
)
from bevpf_core.localization.health import HealthJudge
from bevpf_core.localization.recovery import RecoveringLocalizer, RecoveryConfig
from bevpf_core.localization.runner import FrameResult, RunSpec, RunStepper, build_localizer
from bevpf_core.localization.search_region import SearchRegion
from bevpf_core.networks.model import BevPatchNet

__all__ = [
    "GlobalInitReport",
    "GlobalInitSpec",
    "GlobalInitTrial",
    "KidnapReport",
    "KidnapSpec",
    "KidnapTrial",
    "MapView",
    "RobustnessWorld",
    "gps_like_region",
    "recovery_frame",
    "run_global_init",
    "run_kidnap",
    "settle_frame",
    "summarize_global_init",
    "summarize_kidnap",
]

DEFAULT_SPLITS: tuple[str, ...] = ("seen_test", "unseen_test")


# ---------------------------------------------------------------------------------------- the world


@dataclass
class MapView:
    """One map of the experiment: the network, the orthophoto and its features.

    Attributes:
        net: the network (eval mode).
        geomap: the orthophoto.
        tiles: its aerial features, tile by tile on demand (`MapFeatureTiles`, kept between trials).
        features: the whole map's features (from `tiles`, computed once), or None when the experiment
            searches regions only.
        device: where the network runs.
    """

    net: BevPatchNet
    geomap: GeoMap
    tiles: MapFeatureTiles
    features: MapFeatures | None
    device: str


@dataclass
class RobustnessWorld:
    """What both experiments share: the dataset, its selected routes, and a `MapView` per map they use.

    Attributes:
        dataset: the dataset.
        routes: the selected recordings.
        views: map key → its `MapView`.
        sources_dir: the folder of named source configs (`configs/sources/`).
    """

    dataset: Dataset
    routes: list[RecordingSpec]
    views: dict[str, MapView]
    sources_dir: Path | None = None

    @classmethod
    def open(
        cls,
        manifest_path: Path | str,
        net: BevPatchNet,
        *,
        splits: Sequence[str] | None = DEFAULT_SPLITS,
        routes: Sequence[str] | None = None,
        device: str = "cpu",
        search: GlobalInitConfig | None = None,
        sources_dir: Path | None = None,
        map_config: MapConfig | None = None,
        whole_maps: bool = True,
        tile_cache_mb: float = DEFAULT_TILE_CACHE_MB,
        progress: bool = False,
    ) -> RobustnessWorld:
        """Open a dataset, select routes (`evaluate.select_routes`, as `bevpf eval`), encode their maps' features.

        Args:
            manifest_path: `dataset.yaml` or its folder.
            net: the network (on `device`).
            splits: splits to keep (None: those of `DEFAULT_SPLITS` the dataset has, else all);
                `routes` narrows them and must lie in them.
            routes: recording names to keep.
            device: the network's device.
            search: its `tile_px` / `overlap_px` are used for the map features.
            sources_dir: see `Dataset.source_config`.
            map_config: resolution and cache of the maps (`Dataset.open_maps`), as the runs use them.
            whole_maps: encode each map's features whole now (whole-map searches, kidnap); False:
                only the tiles searches in regions need, when they need them.
            tile_cache_mb: byte budget of each map's kept tiles (`MapFeatureTiles`).
            progress: tqdm bar while encoding.

        Raises:
            DatasetError: a bad manifest, an unknown route or split, or nothing selected.
        """
        dataset = load_dataset(manifest_path)
        if splits is None:  # the conventional test splits the dataset has
            splits = [s for s in DEFAULT_SPLITS if s in dataset.splits()] or None
        selected = select_routes(dataset, splits, routes)
        geomaps = dataset.open_maps(list(dict.fromkeys(r.map for r in selected)), map_config)
        search = GlobalInitConfig() if search is None else search
        views = {}
        for key, geomap in geomaps.items():
            tiles = MapFeatureTiles(net.eval(), geomap, device=device, tile_px=search.tile_px,
                                    overlap_px=search.overlap_px, cache_mb=tile_cache_mb)
            features = None
            if whole_maps:
                from tqdm import tqdm

                with tqdm(total=tiles.tile_grid[0] * tiles.tile_grid[1], desc=f"map features {key}", unit="tile",
                          disable=not progress) as bar:
                    features = region_features(tiles, SearchRegion.whole_map(), 0.0, max_whole_map_km2=math.inf,
                                               progress=lambda done, total: bar.update(1))
            views[key] = MapView(net, geomap, tiles, features, device)
        return cls(dataset, selected, views, sources_dir)

    def view(self, route: RecordingSpec) -> MapView:
        """The map the route drives on."""
        return self.views[route.map]

    def stepper(self, route: RecordingSpec, log: Any, config: BevpfConfig, seed: int, *,
                recovery: bool) -> RunStepper:
        """A `RunStepper` on the route's log with a fresh BEV-Patch-PF (`runner.build_localizer`) that
        scores every particle where it is: on the whole map's features when the route's view has them,
        else on crops and, for a spread cloud, wide windows of the tiles.

        Args:
            route: the route; log: its log (`open_log`).
            config: the filter section is used, and with `recovery` the recovery and global_init sections.
            seed: the filter's seed.
            recovery: a `RecoveringLocalizer` (lost-track monitoring, `config.recovery.action`); else the
                filter alone.
        """
        view = self.view(route)
        spec = RunSpec(log_path=self.dataset.recording_path(route), method="bevpf", device=view.device,
                       seed=int(seed), recovery=recovery)
        tiles = view.tiles if view.features is None else None
        localizer, _ = build_localizer(spec, config, view.geomap, view.net, map_features=view.features,
                                       map_tiles=tiles)
        return RunStepper(log, view.geomap, localizer)

    @property
    def map_encode_s(self) -> float:
        """Seconds spent encoding the maps' features (whole, or the tiles the searches needed so far)."""
        return float(sum(v.tiles.stats.compute_s for v in self.views.values()))

    def open_log(self, route: RecordingSpec) -> tuple[Any, int, int]:
        """The route's log, read with its source config (close it after use), and its frame range
        [start, stop) in the dataset.

        Raises:
            DatasetError: it does not open, has no ground truth to score against, or is off its map.
        """
        log = self.dataset.open_recording(route, self.sources_dir)
        try:
            self.dataset.usable_frames(route, log, self.views[route.map].geomap)
            start, stop = self.dataset.frame_range(route, log)
        except DatasetError:
            if hasattr(log, "close"):
                log.close()
            raise
        return log, start, stop


def _errors(result: FrameResult) -> tuple[float, float]:
    """Position error (m) and absolute heading error (deg) of a frame's estimate against its ground truth (UTM)."""
    gt = np.asarray(result.gt_pose_utm, dtype=np.float64)
    position = float(np.hypot(*(result.pose_utm[:2] - gt[:2])))
    heading = abs(math.remainder(float(result.pose_utm[2] - gt[2]), 2 * math.pi))
    return position, math.degrees(heading)


def _evenly(lo: int, hi: int, n: int) -> list[int]:
    """n distinct integers spread evenly over [lo, hi] (fewer when the range is short)."""
    if hi < lo:
        return []
    return sorted({int(round(v)) for v in np.linspace(lo, hi, n)})


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan


# ---------------------------------------------------------------------------------------- global init


@dataclass(frozen=True)
class GlobalInitSpec:
    """The global-initialisation experiment.

    Attributes:
        frame_counts: the K compared (frames used by the search).
        starts_per_route: start frames per route, spread evenly over it.
        horizon_frames: the filter runs to frame start + horizon − 1 (the second success check).
        success_m: localised = position error below this.
        seed: the filter's seed (and the region's draws: `numpy.random.default_rng([seed, route, start])`).
        region_radius_m: search the 3σ disc of a GPS-like fix of σ = radius / 3 drawn around the truth
            (`gps_like_region`) instead of the whole map; None: the whole map.
    """

    frame_counts: tuple[int, ...] = (1, 3, 5)
    starts_per_route: int = 3
    horizon_frames: int = 30
    success_m: float = 5.0
    seed: int = 0
    region_radius_m: float | None = None

    def __post_init__(self) -> None:
        if not self.frame_counts or min(self.frame_counts) < 1:
            raise ValueError(f"frame counts K must be ≥ 1, got {list(self.frame_counts)}")
        if max(self.frame_counts) > self.horizon_frames:
            raise ValueError(f"K = {max(self.frame_counts)} exceeds the horizon of {self.horizon_frames} frames")
        if self.starts_per_route < 1 or self.success_m <= 0:
            raise ValueError("starts_per_route must be ≥ 1 and success_m positive")
        if self.region_radius_m is not None and not (math.isfinite(self.region_radius_m) and self.region_radius_m > 0):
            raise ValueError(f"region_radius_m must be a finite number > 0, got {self.region_radius_m}")


@dataclass(frozen=True)
class GlobalInitTrial:
    """One (route, start, K) of the global-initialisation experiment.

    Attributes:
        route, split: the route.
        start: the first frame used; ref_frame = start + K − 1 is the frame the modes are poses of.
        frames: K.
        search_s: wall time of the search (the K frames read, their ground branch, correlation, refinement,
            the particles drawn at the modes), seconds.
        top_mode_error_m: position error of the best mode (the search alone).
        mode_rank: index of the first mode within `success_m` of the truth, or None.
        num_modes: modes found.
        error_after_k_m, heading_error_after_k_deg: the filter's error at ref_frame (after its update).
        error_horizon_m, heading_error_horizon_deg: at frame start + horizon − 1.
        errors_m: the filter's position error at every frame from ref_frame to the horizon.
        health: the localisation health shown at those frames (`health.update_health`: "tracking",
            "uncertain" or "lost"), judged afresh from the reference frame.
        times_s: the log stamps of those frames.
        filter_s: wall time of the filter over those frames, seconds.
        region: the region searched (`SearchRegion.to_dict`, map-local), None for the whole map.
        truth_in_region: the reference frame's true position lies in the region (True for the whole map).
        searched_km2: area of the positions searched, km².
        tiles_encoded: map tiles the search encoded (0 when the trials before had encoded them).
    """

    route: str
    split: str
    start: int
    frames: int
    ref_frame: int
    search_s: float
    top_mode_error_m: float
    mode_rank: int | None
    num_modes: int
    error_after_k_m: float
    heading_error_after_k_deg: float
    error_horizon_m: float
    heading_error_horizon_deg: float
    errors_m: list[float]
    filter_s: float
    region: dict[str, Any] | None = None
    truth_in_region: bool = True
    health: list[str] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    searched_km2: float = math.nan
    tiles_encoded: int = 0


@dataclass(frozen=True)
class GlobalInitReport:
    """The global-initialisation experiment's outcome: trials, the spec and configs, the map encoding time,
    the torch threads it ran on, the summary (`summarize_global_init`)."""

    spec: GlobalInitSpec
    trials: list[GlobalInitTrial]
    search: GlobalInitConfig
    map_encode_s: float
    threads: int
    summary: list[dict[str, Any]] = field(default_factory=list)


def gps_like_region(truth_local_xy: np.ndarray, error_xy: np.ndarray, radius_m: float) -> SearchRegion:
    """The region of a GPS-like prior: the 3σ disc (σ = radius / 3 per axis) of the fix `truth + error`.

    Args:
        truth_local_xy: (2,) the true position (map-local).
        error_xy: (2,) the fix's error (drawn from N(0, σ² I) by `run_global_init`).
        radius_m: the disc's radius.

    Returns:
        `SearchRegion.from_gps(fix, σ² I)`: a disc of `radius_m` around the fix, not the truth.
    """
    sigma = radius_m / 3.0
    fix = np.asarray(truth_local_xy, dtype=np.float64) + np.asarray(error_xy, dtype=np.float64)
    return SearchRegion.from_gps(fix, np.eye(2) * sigma**2, k_sigma=3.0, min_radius_m=0.0)


def _global_init_trial(
    world: RobustnessWorld,
    log: Any,
    route: RecordingSpec,
    start: int,
    k: int,
    spec: GlobalInitSpec,
    config: BevpfConfig,
    search: GlobalInitConfig,
    prior_error_xy: np.ndarray | None,
) -> GlobalInitTrial:
    view = world.view(route)
    stepper = world.stepper(route, log, config, spec.seed, recovery=False)
    ref_frame = start + k - 1
    gt_local = view.geomap.utm_to_local(np.asarray(log[ref_frame].gt_pose_utm)[:2])
    region = None
    if spec.region_radius_m is not None:
        assert prior_error_xy is not None
        region = gps_like_region(gt_local, prior_error_xy, spec.region_radius_m)
    features = view.features if region is None else view.tiles
    assert features is not None
    t0 = time.perf_counter()
    result, found = start_global(stepper, view.net, features, search.model_copy(update={"frames": k}), start=start,
                                 region=region)
    assert result is not None and stepper.index == ref_frame
    filter_s = result.timings_s["total"]  # the first update, at the reference frame
    search_s = time.perf_counter() - t0 - filter_s
    mode_errors = [float(np.hypot(*(m.pose_local[:2] - gt_local))) for m in found.modes]
    rank = next((i for i, e in enumerate(mode_errors) if e < spec.success_m), None)
    after_k = _errors(result)
    errors = [after_k[0]]
    judge = HealthJudge(config.health, config.recovery)
    judge(result)
    t0 = time.perf_counter()
    while stepper.index < start + spec.horizon_frames - 1:
        result = stepper.step()
        assert result is not None
        errors.append(_errors(result)[0])
        judge(result)
    filter_s += time.perf_counter() - t0
    horizon = _errors(result)
    inside = True if region is None else bool(region.contains(torch.as_tensor(gt_local, dtype=torch.float64)))
    return GlobalInitTrial(
        route=route.name, split=route.split, start=start, frames=k, ref_frame=ref_frame, search_s=search_s,
        top_mode_error_m=mode_errors[0], mode_rank=rank, num_modes=len(found.modes),
        error_after_k_m=after_k[0], heading_error_after_k_deg=after_k[1],
        error_horizon_m=horizon[0], heading_error_horizon_deg=horizon[1],
        errors_m=errors, filter_s=filter_s,
        region=None if region is None else region.to_dict(), truth_in_region=inside,
        searched_km2=found.searched_km2, tiles_encoded=found.tiles_encoded,
        health=judge.states, times_s=judge.times_s,
    )


def run_global_init(
    world: RobustnessWorld,
    spec: GlobalInitSpec,
    config: BevpfConfig,
    search: GlobalInitConfig,
    *,
    progress: bool = False,
) -> GlobalInitReport:
    """Run the global-initialisation experiment on every selected route (see the module docstring).

    Args:
        world: network, map features, routes (opened with `whole_maps=False` for region trials is
            enough; whole-map trials need the whole maps' features).
        spec: the starts, K values, horizon, success radius and region.
        config: the filter section is used (`filter.tau_s`, `num_particles`, …); the dataset says how to read each log.
        search: the global search (and the particles seeded at its modes).
        progress: a tqdm bar over the trials.

    Returns:
        The report, with `summary` per split and K.

    Raises:
        ValueError: whole-map trials on a world opened without the whole maps' features.
    """
    from tqdm import tqdm

    if spec.region_radius_m is None and any(v.features is None for v in world.views.values()):
        raise ValueError(
            "whole-map global-init trials need the whole maps' features: open the world with whole_maps=True"
        )
    trials: list[GlobalInitTrial] = []
    plan = []
    logs = {}
    try:
        for index, route in enumerate(world.routes):
            log, first, stop = world.open_log(route)
            logs[route.name] = log
            for start in _evenly(first, stop - spec.horizon_frames, spec.starts_per_route):
                error = None  # the GPS-like prior's error: one draw per start, the same for every K
                if spec.region_radius_m is not None:
                    error = np.random.default_rng([spec.seed, index, start]).normal(0.0, spec.region_radius_m / 3.0, 2)
                plan += [(route, start, k, error) for k in spec.frame_counts]
        for route, start, k, error in tqdm(plan, desc="global init", unit="trial", disable=not progress):
            trials.append(
                _global_init_trial(world, logs[route.name], route, start, k, spec, config, search, error)
            )
    finally:
        for log in logs.values():
            if hasattr(log, "close"):
                log.close()
    return GlobalInitReport(
        spec, trials, search, world.map_encode_s, torch.get_num_threads(), summarize_global_init(trials, spec)
    )


def settle_frame(errors_m: Sequence[float], success_m: float) -> int | None:
    """The first index from which every error is below `success_m` (to the end), or None."""
    for i in range(len(errors_m)):
        if all(e < success_m for e in errors_m[i:]):
            return i
    return None


def summarize_global_init(trials: Sequence[GlobalInitTrial], spec: GlobalInitSpec) -> list[dict[str, Any]]:
    """Per split (and "all") and K: trials, shares localised (the search's best mode, the filter's mean
    at frame K and at the horizon), frames for the mean to settle within `success_m`, the median error
    at the horizon, the median search time, the share of trials whose region held the truth and the
    median area searched."""
    rows = []
    splits = sorted({t.split for t in trials})
    for split in [*splits, "all"] if len(splits) > 1 else splits:
        for k in spec.frame_counts:
            group = [t for t in trials if t.frames == k and (split == "all" or t.split == split)]
            if not group:
                continue
            n = len(group)
            rows.append({
                "split": split,
                "frames": k,
                "trials": n,
                "top_mode_within": sum(t.top_mode_error_m < spec.success_m for t in group) / n,
                "any_mode_within": sum(t.mode_rank is not None for t in group) / n,
                "within_after_k": sum(t.error_after_k_m < spec.success_m for t in group) / n,
                "within_horizon": sum(t.error_horizon_m < spec.success_m for t in group) / n,
                "median_settle_frames": _median(
                    [f for f in (settle_frame(t.errors_m, spec.success_m) for t in group) if f is not None]
                ),
                "median_error_horizon_m": _median([t.error_horizon_m for t in group]),
                "median_search_s": _median([t.search_s for t in group]),
                "truth_in_region": sum(t.truth_in_region for t in group) / n,
                "median_searched_km2": _median([t.searched_km2 for t in group]),
            })
    return rows


# ---------------------------------------------------------------------------------------- kidnap


@dataclass(frozen=True)
class KidnapSpec:
    """The kidnap experiment.

    Attributes:
        kidnaps_per_route: kidnap frames per route, spread evenly over it.
        jump_m: how far the particles are moved.
        track_frames: frames tracked from the ground truth before the kidnap.
        recover_within: T, frames after the kidnap a recovery may take.
        hold_frames: a recovery counts when the error stays below `success_m` this many frames.
        success_m: the error radius.
        seed: the filter's seed; the jump directions draw from `numpy.random.default_rng([seed, route, k])`.
    """

    kidnaps_per_route: int = 3
    jump_m: float = 50.0
    track_frames: int = 20
    recover_within: int = 60
    hold_frames: int = 5
    success_m: float = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kidnaps_per_route < 1 or self.track_frames < 1 or self.recover_within < 1 or self.hold_frames < 1:
            raise ValueError("kidnaps_per_route, track_frames, recover_within and hold_frames must be ≥ 1")
        if self.jump_m <= 0 or self.success_m <= 0:
            raise ValueError(f"jump_m and success_m must be positive, got {self.jump_m}, {self.success_m}")


@dataclass(frozen=True)
class KidnapTrial:
    """One kidnap, with recovery on or off.

    Attributes:
        route, split: the route.
        kidnap_frame: k, the frame after whose update the particles were moved.
        recovery: True: recovery on; False: detection only.
        jump_xy_m: (2,) the displacement applied (east, north).
        first_frame: the first frame run; errors_m[i] is the error at frame first_frame + i.
        errors_m: position error at every frame run.
        error_before_m: error at the kidnap frame, before the jump.
        recovered: the error came back below `success_m` (and held) within T frames.
        recover_frames, recover_log_s, recover_wall_s: frames, log seconds and wall seconds from the
            kidnap to the recovery frame (None when not recovered).
        detect_frames: frames from the kidnap to the monitor's first "lost" after it (None: never).
        false_alarms: "lost" declared before the kidnap.
        events: the recovery events (`RecoveryEvent.to_dict`).
        wall_s: wall time of the frames after the kidnap, seconds.
        health: the localisation health shown at every frame run (`health.update_health`, with this
            arm's monitor thresholds).
        times_s: the log stamps of the frames run.
    """

    route: str
    split: str
    kidnap_frame: int
    recovery: bool
    jump_xy_m: list[float]
    first_frame: int
    errors_m: list[float]
    error_before_m: float
    recovered: bool
    recover_frames: int | None
    recover_log_s: float | None
    recover_wall_s: float | None
    detect_frames: int | None
    false_alarms: int
    events: list[dict[str, Any]]
    wall_s: float
    health: list[str] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class KidnapReport:
    """The kidnap experiment's outcome: trials, the spec and configs, the map encoding time, the torch
    threads it ran on, the summary (`summarize_kidnap`)."""

    spec: KidnapSpec
    trials: list[KidnapTrial]
    recovery: RecoveryConfig
    search: GlobalInitConfig
    map_encode_s: float
    threads: int
    summary: list[dict[str, Any]] = field(default_factory=list)


def recovery_frame(errors_m: Sequence[float], after: int, within: int, hold: int, success_m: float) -> int | None:
    """The first index i in (after, after + within] from which `errors_m` stays below `success_m`
    for `hold` entries (or to the end of the list), or None.

    Args:
        errors_m: errors, one per frame.
        after: the index of the kidnap.
        within: frames after it a recovery may take.
        hold: entries the error must stay below the radius.
        success_m: the radius.
    """
    last = min(after + within, len(errors_m) - 1)
    for i in range(after + 1, last + 1):
        window = errors_m[i : i + hold]
        if window and all(e < success_m for e in window):
            return i
    return None


def _jump(geomap: GeoMap, pose_utm: np.ndarray, distance_m: float, rng: np.random.Generator) -> np.ndarray:
    """A displacement of `distance_m` in a random direction that keeps the pose on the map (20 m margin)
    when one of 32 draws does; the last draw otherwise."""
    west, south, east, north = geomap.bounds_utm
    lo = np.array([west, south]) + 20.0
    hi = np.array([east, north]) - 20.0
    for _ in range(32):
        angle = rng.uniform(0.0, 2.0 * math.pi)
        offset = distance_m * np.array([math.cos(angle), math.sin(angle)])
        target = pose_utm[:2] + offset
        if np.all(target >= lo) and np.all(target <= hi):
            break
    return offset


def _kidnap_trial(
    world: RobustnessWorld,
    log: Any,
    route: RecordingSpec,
    route_index: int,
    kidnap: int,
    recovery_on: bool,
    spec: KidnapSpec,
    config: BevpfConfig,
    recovery: RecoveryConfig,
    search: GlobalInitConfig,
) -> KidnapTrial:
    arm = recovery if recovery_on else recovery.model_copy(update={"action": "none"})
    arm_config = config.model_copy(update={"recovery": arm, "global_init": search})
    stepper = world.stepper(route, log, arm_config, spec.seed, recovery=True)
    localizer = stepper.localizer
    assert isinstance(localizer, RecoveringLocalizer)
    first = kidnap - spec.track_frames
    last = min(kidnap + spec.recover_within + spec.hold_frames, len(log))
    rng = np.random.default_rng([spec.seed, route_index, kidnap])
    errors: list[float] = []
    timestamps: list[float] = []
    walls: list[float] = []
    jump = np.zeros(2)
    error_before = math.nan
    kidnap_events = 0
    judge = HealthJudge(arm_config.health, arm)
    for i in range(first, last):
        result = stepper.start(i, np.asarray(log[i].gt_pose_utm, dtype=np.float64)) if i == first else stepper.step()
        assert result is not None
        errors.append(_errors(result)[0])
        judge(result)
        timestamps.append(result.timestamp_s)
        walls.append(time.perf_counter())
        if i == kidnap:
            # The teleport: every particle moves by the same offset (the robot stays where the images are).
            jump = _jump(world.view(route).geomap, result.pose_utm, spec.jump_m, rng)
            localizer.shift_particles(jump)
            error_before = errors[-1]
            kidnap_events = len(localizer.events)
    at = kidnap - first
    hit = recovery_frame(errors, at, spec.recover_within, spec.hold_frames, spec.success_m)
    events = [e.to_dict() for e in localizer.events]
    after = localizer.events[kidnap_events:]
    return KidnapTrial(
        route=route.name, split=route.split, kidnap_frame=kidnap, recovery=recovery_on,
        jump_xy_m=[float(v) for v in jump], first_frame=first, errors_m=errors, error_before_m=error_before,
        recovered=hit is not None,
        recover_frames=None if hit is None else hit - at,
        recover_log_s=None if hit is None else timestamps[hit] - timestamps[at],
        recover_wall_s=None if hit is None else walls[hit] - walls[at],
        detect_frames=None if not after else after[0].frame_index - kidnap,
        false_alarms=kidnap_events,
        events=events,
        wall_s=walls[-1] - walls[at],
        health=judge.states, times_s=judge.times_s,
    )


def run_kidnap(
    world: RobustnessWorld,
    spec: KidnapSpec,
    config: BevpfConfig,
    recovery: RecoveryConfig,
    search: GlobalInitConfig,
    *,
    progress: bool = False,
) -> KidnapReport:
    """Run the kidnap experiment on every selected route, recovery on and off (see the module docstring).

    Args:
        world: network, map features, routes.
        spec: kidnaps per route, jump, frames before and after.
        config: the filter section is used; the dataset says how to read each log.
        recovery: the monitor's thresholds and the recovery action of the "on" arm.
        search: the global search of action "global" / "window".
        progress: a tqdm bar over the trials.

    Returns:
        The report, with `summary` per split and arm.
    """
    from tqdm import tqdm

    if recovery.action == "none":
        raise ValueError("recovery.action 'none' leaves nothing to compare: use global, window or spread")
    trials: list[KidnapTrial] = []
    plan = []
    logs = {}
    try:
        for index, route in enumerate(world.routes):
            log, first, stop = world.open_log(route)
            logs[route.name] = log
            lo, hi = first + spec.track_frames, stop - spec.recover_within - spec.hold_frames
            for kidnap in _evenly(lo, hi, spec.kidnaps_per_route + 2)[1:-1] or _evenly(lo, hi, 1):
                plan += [(route, index, kidnap, on) for on in (True, False)]
        for route, index, kidnap, on in tqdm(plan, desc="kidnap", unit="trial", disable=not progress):
            trials.append(
                _kidnap_trial(world, logs[route.name], route, index, kidnap, on, spec, config, recovery, search)
            )
    finally:
        for log in logs.values():
            if hasattr(log, "close"):
                log.close()
    return KidnapReport(
        spec, trials, recovery, search, world.map_encode_s, torch.get_num_threads(), summarize_kidnap(trials)
    )


def summarize_kidnap(trials: Sequence[KidnapTrial]) -> list[dict[str, Any]]:
    """Per split (and "all") and arm: trials, recovery rate, median time to recover, detection, false alarms."""
    rows = []
    splits = sorted({t.split for t in trials})
    for split in [*splits, "all"] if len(splits) > 1 else splits:
        for on in (True, False):
            group = [t for t in trials if t.recovery == on and (split == "all" or t.split == split)]
            if not group:
                continue
            done = [t for t in group if t.recovered]
            detected = [t for t in group if t.detect_frames is not None]
            rows.append({
                "split": split,
                "recovery": "on" if on else "off",
                "trials": len(group),
                "recovered": len(done) / len(group),
                "median_recover_frames": _median([t.recover_frames for t in done]),
                "median_recover_log_s": _median([t.recover_log_s for t in done]),
                "median_recover_wall_s": _median([t.recover_wall_s for t in done]),
                "detected": len(detected) / len(group),
                "median_detect_frames": _median([t.detect_frames for t in detected]),
                "false_alarms": sum(t.false_alarms for t in group),
                "median_search_s": _median([e["search_s"] for t in group for e in t.events if e["action"] != "none"]),
            })
    return rows
