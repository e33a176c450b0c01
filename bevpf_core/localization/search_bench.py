"""The search-time benchmark: how long a global search in a region of a (large) map takes.

`run_search_bench` searches discs of `radius_m` at a few places of a map (`_bench_places`: its centre,
then round a ring), each twice: the first search there (its map tiles encoded, `MapFeatureTiles`) and
its repeat (every tile from the cache, as when an operator searches again). It records wall and CPU
seconds per search and per km² of region, the search's stages and the process's peak resident set;
`write_search_bench` writes them as JSON and a Markdown table (`docs/results/robustness/search_time.md`).
`bevpf robustness global-init --bench-map MAP` runs it.

Convention: map-local metres (UTM − `GeoMap.origin_utm`); times in seconds, memory in MiB.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from bevpf_core.data.frame import Frame
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.feature_cache import DEFAULT_TILE_CACHE_MB
from bevpf_core.localization.global_init import (
    GlobalInitConfig,
    MapFeatureTiles,
    global_localize,
    relative_poses,
)
from bevpf_core.localization.observation import LearnedObservationModel
from bevpf_core.localization.robustness_report import write_json
from bevpf_core.localization.search_region import SearchRegion
from bevpf_core.networks.model import BevPatchNet

__all__ = ["SearchBench", "SearchTiming", "run_search_bench", "write_search_bench"]


@dataclass(frozen=True)
class SearchTiming:
    """One place of the search-time benchmark: the first search there, then its repeat.

    Attributes:
        center_local_xy: (x, y) map-local centre of the disc searched.
        searched_km2: area of the positions searched, km².
        tiles_encoded: map tiles the first search encoded.
        cold_s, cold_cpu_s: wall and process CPU seconds of the first search (BEVs given; tiles encoded).
        warm_s, warm_cpu_s: the same for the repeat (every tile from the cache).
        stages_s: the first search's `GlobalInitResult.timings_s` (features, correlation, refine, total).
    """

    center_local_xy: tuple[float, float]
    searched_km2: float
    tiles_encoded: int
    cold_s: float
    cold_cpu_s: float
    warm_s: float
    warm_cpu_s: float
    stages_s: dict[str, float]


@dataclass(frozen=True)
class SearchBench:
    """The search-time benchmark's outcome (`run_search_bench`).

    Attributes:
        map_path: the map searched.
        map_km2: its area.
        radius_m: the discs' radius.
        frames: K, frames per search.
        threads: torch CPU threads.
        search: the search's configuration.
        tile_cache_mb: the tiles' byte budget.
        places: one `SearchTiming` per place.
        rss_before_mb, peak_rss_mb: the process's peak resident set before the first search (network,
            map opened, BEVs) and at the end, MiB.
        load_avg: the 1-minute load average before and after (other work on the machine slows the wall times).
    """

    map_path: str
    map_km2: float
    radius_m: float
    frames: int
    threads: int
    search: GlobalInitConfig
    tile_cache_mb: float
    places: list[SearchTiming]
    rss_before_mb: float
    peak_rss_mb: float
    load_avg: tuple[float, float]

    @property
    def summary(self) -> dict[str, float]:
        """Medians over the places: cold / warm wall and CPU seconds, and those per km² searched."""
        def per_km2(key: str) -> float:
            return statistics.median(getattr(t, key) / t.searched_km2 for t in self.places)

        def median(key: str) -> float:
            return statistics.median(getattr(t, key) for t in self.places)

        keys = ("cold_s", "cold_cpu_s", "warm_s", "warm_cpu_s")
        return {
            "searched_km2": median("searched_km2"),
            "tiles_encoded": median("tiles_encoded"),
            **{key: median(key) for key in keys},
            **{f"{key}_per_km2": per_km2(key) for key in keys},
        }


def _bench_places(geomap: GeoMap, radius_m: float, count: int) -> list[np.ndarray]:
    """`count` disc centres on the map: its centre, then evenly round a ring half-way to its edge
    (discs apart when the map is large enough), each at least `radius_m` inside the map."""
    height, width = geomap.shape
    half = np.array([width, height], dtype=np.float64) * geomap.res_m_per_px / 2
    inner = np.maximum(half - radius_m, 0.0)
    ring = inner / 2
    places = [np.zeros(2)]
    for i in range(count - 1):
        angle = 2 * math.pi * i / max(count - 1, 1)
        places.append(np.clip(ring * np.array([math.cos(angle), math.sin(angle)]), -inner, inner))
    return places


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run_search_bench(
    net: BevPatchNet,
    geomap: GeoMap,
    frames: Sequence[Frame],
    *,
    radius_m: float = 500.0,
    places: int = 3,
    search: GlobalInitConfig | None = None,
    device: str = "cpu",
    tile_cache_mb: float = DEFAULT_TILE_CACHE_MB,
    map_path: str = "",
    progress: bool = False,
) -> SearchBench:
    """Time region searches on a map: at each of `places` discs of `radius_m`, the first search (its
    tiles encoded) and its repeat (the tiles cached), from the BEVs of `frames` (K frames joined by their
    odometry; the scores do not depend on the map matching them, so any recording times any map).

    Args:
        net: the network.
        geomap: the map searched (e.g. `bevpf_core.geo.bench_map.write_bench_map`'s 100 km²).
        frames: the K frames of one search (a recording's, any map).
        radius_m: the discs' radius.
        places: discs searched (`_bench_places`: the centre, then round a ring).
        search: the search's configuration; default `GlobalInitConfig()`.
        device: where the network runs.
        tile_cache_mb: the tiles' byte budget (`MapFeatureTiles`).
        map_path: recorded in the result.
        progress: a tqdm bar over the places.

    Returns:
        The `SearchBench`.
    """
    from tqdm import tqdm

    search = GlobalInitConfig() if search is None else search
    model = LearnedObservationModel(net.eval(), geomap, device=device)
    bevs = [model.observe(frame).bev for frame in frames]
    T_ref_robot = relative_poses(np.stack([np.asarray(f.odom_pose, dtype=np.float64) for f in frames]))
    tiles = MapFeatureTiles(net, geomap, device=device, tile_px=search.tile_px, overlap_px=search.overlap_px,
                            cache_mb=tile_cache_mb)
    rss_before, load_before = _peak_rss_mb(), os.getloadavg()[0]
    timings = []
    for center in tqdm(_bench_places(geomap, radius_m, places), desc="search time", unit="place", disable=not progress):
        region = SearchRegion.disc(center, radius_m)
        runs = []
        for _ in range(2):  # the first search here, then its repeat
            wall, cpu = time.perf_counter(), time.process_time()
            result = global_localize(net, tiles, bevs, T_ref_robot, search, region=region)
            runs.append((time.perf_counter() - wall, time.process_time() - cpu, result))
        (cold_s, cold_cpu, first), (warm_s, warm_cpu, _) = runs
        timings.append(SearchTiming(
            center_local_xy=(float(center[0]), float(center[1])), searched_km2=first.searched_km2,
            tiles_encoded=first.tiles_encoded, cold_s=cold_s, cold_cpu_s=cold_cpu, warm_s=warm_s, warm_cpu_s=warm_cpu,
            stages_s=dict(first.timings_s),
        ))
    height, width = geomap.shape
    return SearchBench(
        map_path=map_path, map_km2=height * width * geomap.res_m_per_px**2 / 1e6, radius_m=float(radius_m),
        frames=len(frames), threads=torch.get_num_threads(), search=search, tile_cache_mb=float(tile_cache_mb),
        places=timings, rss_before_mb=rss_before, peak_rss_mb=_peak_rss_mb(),
        load_avg=(load_before, os.getloadavg()[0]),
    )


def write_search_bench(bench: SearchBench, out_dir: Path | str, *, command: str = "") -> dict[str, Path]:
    """Write ``search_bench.json`` (everything) and ``search_bench.md`` (per place and the medians).
    Returns the paths by file name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = bench.summary
    data = {"command": command, **asdict(bench), "search": bench.search.model_dump(mode="json"), "summary": summary}
    written = {"search_bench.json": write_json(out / "search_bench.json", data)}
    lines = [
        f"# Global search in a {bench.radius_m:g} m-radius region of a {bench.map_km2:.3g} km² map",
        "",
        f"Map `{bench.map_path}`; {bench.frames} frame(s) per search; {bench.search.yaw_bins} heading bins, "
        f"search stride {bench.search.search_stride}, top {bench.search.top_k} modes; torch threads {bench.threads}; "
        f"tile cache {bench.tile_cache_mb:g} MiB. 'First' is the first search at a place (its map tiles encoded), "
        "'repeat' the same search again (the tiles from the cache, as when the operator searches again). CPU s is "
        "the process's CPU time: what a quiet machine's wall time would be on one thread; the wall times ran "
        f"at a load average of {bench.load_avg[0]:.1f} → {bench.load_avg[1]:.1f}.",
        "",
        "| place (map-local m) | km² searched | tiles encoded | first: wall s | CPU s | s / km² (wall) "
        "| repeat: wall s | CPU s | features / correlation / refine s (first) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in bench.places:
        stages = " / ".join(f"{t.stages_s[k]:.2f}" for k in ("features", "correlation", "refine"))
        lines.append(
            f"| ({t.center_local_xy[0]:.0f}, {t.center_local_xy[1]:.0f}) | {t.searched_km2:.3f} | {t.tiles_encoded} "
            f"| {t.cold_s:.2f} | {t.cold_cpu_s:.2f} | {t.cold_s / t.searched_km2:.2f} | {t.warm_s:.2f} "
            f"| {t.warm_cpu_s:.2f} | {stages} |"
        )
    lines += [
        "",
        f"Median: first search {summary['cold_s']:.2f} s wall ({summary['cold_s_per_km2']:.2f} s/km²), "
        f"{summary['cold_cpu_s']:.2f} s CPU ({summary['cold_cpu_s_per_km2']:.2f} s/km²); "
        f"repeat {summary['warm_s']:.2f} s wall, {summary['warm_cpu_s']:.2f} s CPU. "
        f"Peak resident set {bench.peak_rss_mb:.0f} MiB "
        f"({bench.rss_before_mb:.0f} MiB before the first search).",
    ]
    if command:
        lines += ["", f"Command: `{command}`"]
    md = out / "search_bench.md"
    md.write_text("\n".join(lines) + "\n")
    written["search_bench.md"] = md
    return written

