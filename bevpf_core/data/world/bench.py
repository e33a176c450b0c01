"""Rendering benchmark: ground frames per second of one process on one core."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.assets import build_assets
from bevpf_core.data.world.presets import WorldConfig, preset
from bevpf_core.data.world.raster import stream_rng
from bevpf_core.data.world.render import Camera, single_threaded
from bevpf_core.data.world.routes import plan_routes

__all__ = ["BenchResult", "benchmark_render"]


@dataclass(frozen=True)
class BenchResult:
    """The timing of `benchmark_render`.

    Attributes:
        world: the world's name.
        width_px, height_px: frame size.
        frames: frames timed.
        seconds: wall time of the timed frames.
        build_s: wall time to generate the world and prepare it for rendering (not in `seconds`).
    """

    world: str
    width_px: int
    height_px: int
    frames: int
    seconds: float
    build_s: float

    @property
    def fps(self) -> float:
        return self.frames / self.seconds

    def __str__(self) -> str:
        return (
            f"{self.world}: {self.frames} frames of {self.width_px}×{self.height_px} RGB-D in {self.seconds:.2f} s "
            f"= {self.fps:.2f} frames/s (one process, one thread; world built in {self.build_s:.1f} s)"
        )


def benchmark_render(
    preset_or_config: str | WorldConfig = "demo", seed: int = 0, size_px: int = 256, frames: int = 30
) -> BenchResult:
    """Time the ground renderer on square `size_px` frames along the world's first route.

    The world's own camera (field of view, height, pitch) is used at the given size; one warm-up
    frame is rendered first; torch runs single-threaded, as in the generator's workers.
    """
    if size_px < 8 or frames < 1:
        raise ValueError(f"bench: size_px must be ≥ 8 and frames ≥ 1, got {size_px} and {frames}")
    config = preset(preset_or_config) if isinstance(preset_or_config, str) else preset_or_config
    start = time.perf_counter()
    assets = build_assets(config, seed)
    route = plan_routes(assets.world.trails, config.drive, config.camera.rate_hz, seed)[0]
    build_s = time.perf_counter() - start
    renderer = assets.renderer(Camera.of(config.camera, size_px, size_px))
    idx = np.linspace(0, len(route.t_s) - 1, frames + 1).astype(int)
    rng = stream_rng(seed, "bench")
    with single_threaded():
        renderer.render(route.pose_local[idx[0]], rng)
        start = time.perf_counter()
        for i in idx[1:]:
            renderer.render(route.pose_local[i], rng)
        seconds = time.perf_counter() - start
    return BenchResult(config.name, size_px, size_px, frames, seconds, build_s)
