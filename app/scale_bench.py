"""`bevpf bench --map-km2 1,10,100`: how opening a map, the filter and the console scale with map area.

Per area, a procedural orthophoto COG is made once (`bevpf_core.geo.bench_map`, cached under
`$BEVPF_CACHE/bench-maps`), centred on the demo world's map so that the demo recording (`route_06`)
replays on it — its pixels are not the demo's, so the estimate wanders, but every frame does the
work of a real one: the aerial crop is read from the big map, encoded and scored. Each figure is
measured in a fresh process, as a user meets it:

- **open**: `GeoMap.open` of the COG (median of 3 processes);
- **frame**: median milliseconds per frame of `bevpf run` over the first frames of the recording
  (reading included), one torch thread; the lower of two runs (other work on the machine only adds);
- **console**: `bevpf console --map M --log route_06` on loopback; a headless Chromium loads the page
  (the bytes it receives until `warmup_s` after the map view appears are the "load" figure), plays
  the recording for `play_s` seconds, zooms into the map; then the console process's peak resident
  set (VmHWM, children included) is read.

Targets (issue 12): open ≤ 2 s and console peak RSS ≤ 1.5 GB at the largest area, per-frame time at
the largest area within 10 % of the smallest, ≤ 5 MB sent to a browser at load whatever the area.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["MapScaleRow", "bench_map_path", "format_map_scale", "run_map_scale_bench", "write_map_scale"]

OPEN_TARGET_S = 2.0
RSS_TARGET_MB = 1536.0
FRAME_TARGET_RATIO = 1.10
LOAD_TARGET_MB = 5.0


@dataclass
class MapScaleRow:
    """The figures of one map area (see the module docstring)."""

    area_km2: float
    side_px: int
    file_mb: float
    open_s: float
    frame_ms: float
    load_mb: float
    console_peak_rss_mb: float
    frames: int


def bench_map_path(area_km2: float, res_m_per_px: float, cache_dir: Path) -> Path:
    """Where the bench map of `area_km2` is cached."""
    return cache_dir / f"bench_{area_km2:g}km2_{res_m_per_px:g}m.tif"


def run_map_scale_bench(
    areas_km2: Sequence[float],
    *,
    res_m_per_px: float = 0.3,
    frames: int = 40,
    play_s: float = 20.0,
    warmup_s: float = 6.0,
    cache_dir: Path | None = None,
    chromium: Path = Path("/usr/bin/chromium"),
    say: Callable[[str], None] = print,
) -> list[MapScaleRow]:
    """Measure each area in turn (see the module docstring); maps are made on first use."""
    from app.console.demo import DEMO_LOG, demo_model_path, ensure_demo_world
    from bevpf_core.data.dataset import load_dataset
    from bevpf_core.geo import GeoMap
    from bevpf_core.geo.bench_map import bench_map_side_px, write_bench_map

    world = ensure_demo_world(progress=True)
    dataset = load_dataset(world)
    (recording,) = [r for r in dataset.spec.recordings if r.name == DEMO_LOG]
    log_path = dataset.root / recording.path
    with GeoMap.open(dataset.root / dataset.spec.maps[recording.map].path) as demo_map:
        centre, epsg = tuple(float(v) for v in demo_map.origin_utm), demo_map.epsg
        west, south, east, north = demo_map.bounds_utm
    demo_km2 = (east - west) * (north - south) / 1e6
    if min(areas_km2) < demo_km2 * 0.999:
        raise ValueError(f"--map-km2: every area must hold the demo world's map ({demo_km2:g} km²), where the "
                         f"recording replays; got {min(areas_km2):g} km²")
    cache_dir = cache_dir or Path(os.environ.get("BEVPF_CACHE", Path.home() / ".cache" / "bevpf")) / "bench-maps"
    rows = []
    for area in areas_km2:
        path = bench_map_path(area, res_m_per_px, cache_dir)
        if not path.is_file():
            say(f"{area:g} km²: making the map {path} (once) …")
            write_bench_map(path, area, res_m_per_px=res_m_per_px, centre_utm=centre, epsg=epsg)
        say(f"{area:g} km²: opening")
        open_s = statistics.median(_open_seconds(path) for _ in range(3))
        say(f"{area:g} km²: {frames} frames of bevpf run")
        frame_ms = min(_frame_ms(log_path, path, demo_model_path(), frames) for _ in range(2))  # the quieter of two
        say(f"{area:g} km²: console + browser ({play_s:g} s playing)")
        load_mb, rss_mb = _console_figures(log_path, path, demo_model_path(), chromium, warmup_s, play_s)
        rows.append(MapScaleRow(area_km2=float(area), side_px=bench_map_side_px(area, res_m_per_px),
                                file_mb=path.stat().st_size / 2**20, open_s=open_s, frame_ms=frame_ms,
                                load_mb=load_mb, console_peak_rss_mb=rss_mb, frames=frames))
    return rows


def _open_seconds(path: Path) -> float:
    code = ("import time; t = time.perf_counter(); from bevpf_core.geo import GeoMap; "
            f"GeoMap.open({str(path)!r}).crop((0.0, 0.0), 256); print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def _frame_ms(log: Path, map_path: Path, model: Path, frames: int) -> float:
    with tempfile.TemporaryDirectory(prefix="bevpf-scale-") as tmp:
        cmd = [sys.executable, "-m", "app.cli", "run", "--log", str(log), "--map", str(map_path), "--model",
               str(model), "--frames", f"0:{frames}", "--threads", "1", "--out", tmp, "--no-plot", "--quiet"]
        subprocess.run(cmd, capture_output=True, text=True, check=True)
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    return float(summary["timings_median_ms"]["total"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _console(log: Path, map_path: Path, model: Path) -> Iterator[tuple[str, subprocess.Popen]]:
    """`bevpf console` on the recording shown on the bench map: a one-recording dataset says so (a bag
    remembers the map it was recorded on, and a console refuses it on another unless a dataset pairs them)."""
    import httpx
    import yaml

    port = _free_port()
    folder = Path(tempfile.mkdtemp(prefix="bevpf-scale-console-"))
    (folder / "dataset.yaml").write_text(yaml.safe_dump({
        "format_version": 1, "name": "scale_bench", "maps": {"bench": {"path": str(map_path)}},
        "recordings": [{"name": log.name, "path": str(log), "map": "bench", "split": "unseen_test",
                        "source": "default"}],
    }))
    cmd = [sys.executable, "-m", "app.cli", "console", "--dataset", str(folder / "dataset.yaml"), "--log", log.name,
           "--model", str(model), "--port", str(port), "--no-journal", "--threads", "1"]
    process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300.0
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"bevpf console exited ({process.returncode}): {process.stderr.read()[-2000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{url}/api/state", timeout=5.0).status_code == 200:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError("bevpf console did not answer within 300 s")
            time.sleep(0.5)
        yield url, process
    finally:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
        shutil.rmtree(folder, ignore_errors=True)


def _peak_rss_mb(pid: int) -> float:
    """VmHWM of a process and its children (MiB)."""
    total = 0.0
    pids = [pid]
    with contextlib.suppress(OSError):
        pids += [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    for p in pids:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    total += int(line.split()[1]) / 1024
    return total


def _console_figures(log: Path, map_path: Path, model: Path, chromium: Path, warmup_s: float, play_s: float
                     ) -> tuple[float, float]:
    from app.console_probe import keep_playing, page_load

    with _console(log, map_path, model) as (url, process), \
            page_load(url, chromium=chromium, viewport={"width": 1600, "height": 1000}, warmup_s=warmup_s) as (page, initial):
        load_mb = sum(c.bytes for c in initial.channels.values()) / 1e6
        with keep_playing(url, speed=10.0):
            page.wait_for_timeout(play_s * 500.0)
            frame = page.frame_locator("#map").locator("canvas").first
            box = frame.bounding_box()
            if box is not None:  # zoom into the map: the tile pyramid reads finer levels
                page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
                for _ in range(12):
                    page.mouse.wheel(0, -400)
                    page.wait_for_timeout(150)
            page.wait_for_timeout(play_s * 500.0)
        rss_mb = _peak_rss_mb(process.pid)
    return load_mb, rss_mb


def format_map_scale(rows: Sequence[MapScaleRow], *, header: str = "") -> str:
    """The rows as a Markdown table with the targets checked (after `header`, when given)."""
    lines = [header, ""] if header else []
    lines += ["| map | side (px) | file (MiB) | open (s) | frame (ms) | load (MB) | console peak RSS (MB) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.area_km2:g} km² | {r.side_px} | {r.file_mb:.0f} | {r.open_s:.2f} | {r.frame_ms:.1f} | "
                     f"{r.load_mb:.2f} | {r.console_peak_rss_mb:.0f} |")
    if rows:
        big, small = max(rows, key=lambda r: r.area_km2), min(rows, key=lambda r: r.area_km2)
        ratio = big.frame_ms / small.frame_ms
        checks = [
            (f"open ≤ {OPEN_TARGET_S:g} s at {big.area_km2:g} km²", big.open_s <= OPEN_TARGET_S, f"{big.open_s:.2f} s"),
            (f"console peak RSS ≤ {RSS_TARGET_MB / 1024:g} GB at {big.area_km2:g} km²",
             big.console_peak_rss_mb <= RSS_TARGET_MB, f"{big.console_peak_rss_mb:.0f} MB"),
            (f"frame time at {big.area_km2:g} km² within 10 % of {small.area_km2:g} km²",
             ratio <= FRAME_TARGET_RATIO, f"×{ratio:.3f}"),
            (f"≤ {LOAD_TARGET_MB:g} MB to a browser at load, every area",
             all(r.load_mb <= LOAD_TARGET_MB for r in rows), f"max {max(r.load_mb for r in rows):.2f} MB"),
        ]
        lines += ["", "| target | measured | verdict |", "|---|---:|---|"]
        lines += [f"| {name} | {value} | {'met' if ok else 'NOT met'} |" for name, ok, value in checks]
    return "\n".join(lines)


def write_map_scale(rows: Sequence[MapScaleRow], out_dir: Path, *, header: str = "") -> tuple[Path, Path]:
    """`bench_map_scale.md` (`header`, the table, the targets) and `.json` in `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / "bench_map_scale.md", out_dir / "bench_map_scale.json"
    md.write_text(format_map_scale(rows, header=header) + "\n")
    js.write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n")
    return md, js
