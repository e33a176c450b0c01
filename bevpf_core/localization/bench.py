"""Per-module latency of BEV-Patch-PF, as in the paper's Table III, and its scaling with the particle count.

`run_bench(model, device=..., particle_counts=...)` times, on synthetic inputs of the model's sizes
(a ground plane seen by a camera 1.5 m up and pitched 10° down, so the share of valid BEV cells is that
of a real frame; random image texture and orthophoto — latency does not depend on the weights):

- the ground encoder, BEV mapper and BEV encoder (the ground branch, once per frame),
- the aerial encoder (once per aerial crop: every frame in the paper, rarely with the feature cache),
- the patch sampler (sampling grids + bilinear reads of F) and the scoring head (cosines, weighted sum),
  separately, chunk by chunk exactly as `networks.scoring.score_poses` runs them,
- resampling (systematic resampling + jitter),
- end to end: `LearnedObservationModel.observe` + `ParticleFilter.step`, with the aerial cache
  reusing the crop (the steady state) and with a new crop per frame (the paper),

as medians over `repeats` runs after `warmup` runs, synchronising CUDA around every timed call, with
the number of CPU threads and the load average recorded. Peak memory (`peak_memory_mib`) is measured
twice per N: what `repeats` calls of `BevPatchNet.score` add at their peak, which stays flat in N when
the scoring's chunks keep the heap flat, and what the timed cached end-to-end frames add (CUDA:
`max_memory_allocated`; CPU: the growth of the peak resident set).
`check_targets` checks the latency targets (`TARGET_RATE`, `TARGET_SCALING`) on the end-to-end times;
`write_bench` writes the result and those checks as JSON and Markdown.

The per-module comparison of architectures is `module_bench`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bevpf_core.config.model import ModelConfig
from bevpf_core.config.schema import FilterConfig
from bevpf_core.data.frame import Frame
from bevpf_core.filter.particle_filter import ParticleFilter
from bevpf_core.filter.resampling import apply_jitter, systematic_resample
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.feature_cache import crop_tensor
from bevpf_core.localization.observation import LearnedObservationModel, prepare_ground_input
from bevpf_core.networks.model import BevPatchNet, build_model, model_config
from bevpf_core.networks.patch_sampler import affine_grid_points, feature_transform, pose_grid_affines
from bevpf_core.networks.scoring import (
    ScoredCells,
    chunk_size_for_budget,
    cosine_head,
    sample_cells,
    scored_cells,
)

__all__ = [
    "BenchResult",
    "PAPER_TABLE_III_MS",
    "TargetCheck",
    "bench_frame",
    "environment",
    "check_targets",
    "format_markdown",
    "peak_memory_mib",
    "run_bench",
    "write_bench",
]

MODULES = (
    "ground_encoder", "bev_mapper", "bev_encoder", "aerial_encoder", "patch_sampler", "scoring_head", "resampling"
)
PAPER_TABLE_III_MS = {
    "RTX 3080 (TensorRT FP16)": {
        "ground_encoder": 3.85, "bev_mapper": 3.82, "bev_encoder": 1.17, "aerial_encoder": 3.96,
        "patch_sampler": 2.91, "scoring_head": 5.80, "total": 34.96,
    },
    "Tesla T4 (TensorRT FP16)": {
        "ground_encoder": 10.75, "bev_mapper": 11.64, "bev_encoder": 3.47, "aerial_encoder": 11.04,
        "patch_sampler": 9.84, "scoring_head": 27.66, "total": 92.36,
    },
}
"""The paper's per-module latency (ms; its total includes I/O), paper Table III; docs/design.md §4."""

TARGET_RATE = (128, 5.0)
"""Target of the `lite` model on 2 CPU cores: (N, Hz), end-to-end frames (aerial cache) at ≥ 5 Hz with N = 128."""
TARGET_SCALING = (128, 1024, 2.0)
"""Target of every model: a frame with N = 1024 particles costs at most 2× one with N = 128."""

CAMERA_HEIGHT_M = 1.5
CAMERA_PITCH_DEG = 10.0
CAMERA_WH = (256, 192)
MAX_DEPTH_M = 60.0


@dataclass
class BenchResult:
    """Everything `run_bench` measured (milliseconds, MiB).

    Attributes:
        model: the architecture's name; params_m: its parameters (millions).
        score_budget_mib: the scoring chunk budget of the config (`ModelConfig.score_memory_budget_mib`).
        score_chunk: particles per scoring chunk on the device (`networks.scoring.chunk_size_for_budget`:
            the budget, capped on CPU).
        device: the device; threads: torch CPU threads; load_avg: 1-minute load average before and after.
        repeats, warmup: timed and untimed runs per measurement.
        valid_cell_frac: share of BEV cells with lifted points in the synthetic frame.
        modules_ms: module → median ms at `particle_counts[0]` (the Table III row).
        scaling: one dict per N: patch_sampler, scoring_head, resampling, frame_cached (end to end, aerial
            reused), aerial_recomputed (crops encoded during those frames), score_peak_mib (the peak memory
            `repeats` calls of `BevPatchNet.score` add), peak_mib (the peak memory the timed cached frames
            add), and the sums total_cached_ms / total_uncached_ms of the module medians.
        frame_per_frame_ms: end-to-end median with a new aerial crop every frame, at `particle_counts[0]`.
        score_check_max_abs_diff: max |scores from the timed pieces − `BevPatchNet.score`| (sanity).
        environment: Python, torch, platform.
    """

    model: str
    params_m: float
    score_budget_mib: float
    score_chunk: int
    device: str
    threads: int
    load_avg: tuple[float, float]
    repeats: int
    warmup: int
    particle_counts: list[int]
    valid_cell_frac: float
    modules_ms: dict[str, float]
    scaling: list[dict[str, float]]
    frame_per_frame_ms: float
    score_check_max_abs_diff: float
    environment: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def sync_device(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync_device(device)
        start = time.perf_counter()
        fn()
        sync_device(device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _rss_kib(field_name: str) -> int:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    raise OSError(f"/proc/self/status has no {field_name}")


def peak_memory_mib(fn: Callable[[], Any], device: torch.device) -> float:
    """Peak memory `fn` adds while it runs, MiB.

    CUDA: the peak of `max_memory_allocated` above what was allocated before. CPU (Linux): the growth of
    the process's peak resident set (VmHWM, reset through /proc/self/clear_refs) above its resident
    set before the call — large tensors are mmapped and returned on free, so this tracks the working
    memory; NaN where /proc is not available.
    """
    if device.type == "cuda":
        sync_device(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        sync_device(device)
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")  # resets VmHWM to the current RSS
        base = _rss_kib("VmRSS")
    except OSError:
        return math.nan
    fn()
    return max(_rss_kib("VmHWM") - base, 0) / 1024


def bench_frame(rng: np.random.Generator) -> Frame:
    """A synthetic 256 × 192 RGB-D frame: random texture, depth of flat ground seen from 1.5 m, pitched 10° down.

    Depth is the z-depth of the ray's intersection with the ground plane (0 above the horizon and
    beyond 60 m), so lifting fills the BEV like a real frame over open ground.
    """
    width, height = CAMERA_WH
    f = width / 2.0
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    pitch = math.radians(CAMERA_PITCH_DEG)
    # Optical axes in the robot frame: z_cam forward and down by `pitch`, x_cam right, y_cam down.
    z_cam = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    x_cam = np.array([0.0, -1.0, 0.0])
    y_cam = np.cross(z_cam, x_cam)
    T_robot_camera = np.eye(4)
    T_robot_camera[:3, :3] = np.stack([x_cam, y_cam, z_cam], axis=1)
    T_robot_camera[:3, 3] = (0.4, 0.0, CAMERA_HEIGHT_M)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], axis=-1)  # z = 1
    rays_z_robot = rays_cam @ T_robot_camera[2, :3]  # (H, W) vertical component per unit z-depth
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(rays_z_robot < 0, -CAMERA_HEIGHT_M / rays_z_robot, 0.0)
    depth = np.where(depth <= MAX_DEPTH_M, depth, 0.0).astype(np.float32)
    return Frame(
        timestamp_s=0.0,
        rgb=rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8),
        depth_m=depth,
        K=K,
        T_robot_camera=T_robot_camera,
        odom_pose=np.zeros(3),
    )


def synthetic_map(crop_px: int, res_m_per_px: float, rng: np.random.Generator) -> GeoMap:
    side = 2 * crop_px
    image = rng.integers(0, 256, size=(side, side, 3), dtype=np.uint8)
    return GeoMap(image, None, epsg=32617, west_utm=600_000.0, north_utm=4_480_000.0, res_m_per_px=res_m_per_px)


def _chunk_size(net: BevPatchNet, scored: ScoredCells, F_aerial: Tensor, device: torch.device) -> int:
    """Particles per scoring chunk, as `networks.scoring.score_poses` chooses them for one frame."""
    return chunk_size_for_budget(
        net.config.score_memory_budget_mib * 2**20,
        batch=1,
        feature_dim=F_aerial.shape[1],
        num_cells=scored.cells.shape[1],
        element_size=F_aerial.element_size(),
        device=device,
    )


def _timed_score(
    net: BevPatchNet, bev, F_aerial: Tensor, T_local_feat: Tensor, poses: Tensor, device: torch.device
) -> tuple[Tensor, float, float]:
    """`BevPatchNet.score(bev, F_aerial, poses, T_local_feat)` timed by stage: (scores (N,), sampler s, head s).

    Runs exactly the pieces `networks.scoring.score_poses` runs — the per-frame scored cells and the
    per-pose affines once, then per chunk the sampling grid and bilinear read (the patch sampler) and
    the weighted cosines (the scoring head) — reading the clock between the stages (CUDA synchronised).
    The per-frame constants count as the patch sampler's.
    """
    cfg = net.config
    sync_device(device)
    t0 = time.perf_counter()
    scored = scored_cells(bev.G, bev.C_logits, bev.valid, cfg.score_normalization, dtype=F_aerial.dtype)
    A = pose_grid_affines(poses[None], T_local_feat[None], F_aerial.shape[-2:], net.bev_hw, bev.res_m_per_px)
    chunk = _chunk_size(net, scored, F_aerial, device)
    sync_device(device)
    sampler_s, head_s = time.perf_counter() - t0, 0.0
    scores = F_aerial.new_empty(A.shape[:2])  # one output, as `score_poses` (it keeps the heap flat)
    for start in range(0, poses.shape[0], chunk):
        part = slice(start, start + chunk)
        t0 = time.perf_counter()
        samples = sample_cells(F_aerial, affine_grid_points(A[:, part], scored.cells))
        sync_device(device)
        t1 = time.perf_counter()
        scores[:, part] = cosine_head(samples, scored.G_unit, scored.weight)
        sync_device(device)
        sampler_s += t1 - t0
        head_s += time.perf_counter() - t1
    return scores[0], sampler_s, head_s


def _median_stages_ms(
    fn: Callable[[], tuple[Tensor, float, float]], repeats: int, warmup: int
) -> tuple[Tensor, float, float]:
    """Run a staged timing `warmup + repeats` times: its last result and the median ms of each stage."""
    for _ in range(warmup):
        fn()
    sampler, head = [], []
    for _ in range(repeats):
        result, sampler_s, head_s = fn()
        sampler.append(sampler_s)
        head.append(head_s)
    return result, 1e3 * statistics.median(sampler), 1e3 * statistics.median(head)


def run_bench(
    model: str | ModelConfig = "lite",
    *,
    device: torch.device | str = "cpu",
    particle_counts: Sequence[int] = (128, 512, 1024, 2048, 8192),
    repeats: int = 5,
    warmup: int = 2,
    threads: int | None = None,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> BenchResult:
    """Time every module of a frame and the particle-dependent parts for each N (see the module docstring).

    Args:
        model: a registered architecture ("lite", "paper") or a `ModelConfig` (random weights: latency
            does not depend on them).
        device: "cpu" or a CUDA device.
        particle_counts: the N to measure; the first is the Table III row's.
        repeats: timed runs per measurement (the median is reported); warmup: untimed runs before.
        threads: torch CPU threads to use (None: leave torch's setting); the number used is reported.
        seed: seeds the weights and the synthetic inputs.
        progress: called with a short message before each measurement (e.g. `print`).

    Returns:
        The `BenchResult`.
    """
    if not particle_counts or any(int(n) <= 0 for n in particle_counts):
        raise ValueError(f"particle_counts must be positive integers, got {list(particle_counts)}")
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be ≥ 1 and warmup ≥ 0, got {repeats} and {warmup}")
    device = torch.device(device)
    if threads is not None:
        torch.set_num_threads(int(threads))
    say = progress or (lambda message: None)
    load_before = os.getloadavg()[0]
    config = model_config(model) if isinstance(model, str) else model
    config = config.model_copy(update={"ground_weights_path": None, "aerial_weights_path": None})
    with torch.random.fork_rng(devices=[]):  # module construction draws from the global generator
        torch.manual_seed(seed)
        net = build_model(config).to(device).eval()
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    frame = bench_frame(rng)
    geomap = synthetic_map(config.aerial_crop_px, 0.3, rng)
    res = geomap.res_m_per_px

    def time_it(fn: Callable[[], Any]) -> float:
        return median_ms(fn, device, repeats, warmup)

    modules: dict[str, float] = {}
    with torch.inference_mode():
        ground = prepare_ground_input(frame, config.ground_image_px, device)
        res_t = torch.tensor([res], device=device)
        image_hw = tuple(ground.rgb.shape[-2:])
        say("ground encoder")
        modules["ground_encoder"] = time_it(lambda: net.ground_encoder(ground.rgb))
        features = net.ground_encoder(ground.rgb)
        say("BEV mapper")

        def mapper():
            return net.bev_mapper(features, ground.depth_m, ground.K, ground.T_robot_camera, res_t, image_hw)

        modules["bev_mapper"] = time_it(mapper)
        bev_grid, valid = mapper()
        say("BEV encoder")
        modules["bev_encoder"] = time_it(lambda: net.bev_encoder(bev_grid, valid))
        bev = net.encode_ground(ground.rgb, ground.depth_m, ground.K, ground.T_robot_camera, res)
        crop = geomap.crop(np.zeros(2), config.aerial_crop_px)
        crop_rgb = crop_tensor(crop, device)
        say("aerial encoder")
        modules["aerial_encoder"] = time_it(lambda: net.encode_aerial(crop_rgb))
        F_aerial = net.encode_aerial(crop_rgb)
        T_local_feat = feature_transform(torch.from_numpy(crop.T_local_crop)).to(device)
        scored = scored_cells(bev.G, bev.C_logits, bev.valid, config.score_normalization, dtype=F_aerial.dtype)
        score_chunk = _chunk_size(net, scored, F_aerial, device)

    counts = [int(n) for n in particle_counts]
    scaling: list[dict[str, float]] = []
    check = 0.0
    frame_per_frame_ms = math.nan
    for k, n in enumerate(counts):
        poses = torch.cat(
            [3.0 * torch.randn(n, 2, generator=generator), (math.pi / 18) * torch.randn(n, 1, generator=generator)],
            dim=1,
        ).to(device)
        log_w = torch.log_softmax(torch.randn(n, generator=generator), dim=0).to(device)
        jitter = torch.tensor([0.1, 0.1, 0.1], device=device)
        with torch.inference_mode():
            say(f"N = {n}: patch sampler, scoring head, resampling")
            scores, sampler_ms, head_ms = _median_stages_ms(
                lambda: _timed_score(net, bev, F_aerial, T_local_feat, poses, device), repeats, warmup
            )
            reference: dict[str, Tensor] = {}

            def score_repeatedly() -> None:
                for _ in range(repeats):
                    reference["scores"] = net.score(bev, F_aerial, poses, T_local_feat)

            score_peak = peak_memory_mib(score_repeatedly, device)
            check = max(check, float((scores - reference["scores"]).abs().max()))

            def resample() -> Tensor:
                idx = systematic_resample(log_w, generator)
                return apply_jitter(poses[idx], jitter, generator)

            resample_ms = time_it(resample)

        say(f"N = {n}: end to end")
        frame_ms, recomputed, peak = _end_to_end(net, geomap, frame, n, device, "reuse", repeats, warmup, seed)
        if k == 0:
            frame_per_frame_ms, _, _ = _end_to_end(net, geomap, frame, n, device, "per_frame", repeats, warmup, seed)
        ground_ms = modules["ground_encoder"] + modules["bev_mapper"] + modules["bev_encoder"]
        row = {
            "num_particles": n,
            "patch_sampler": sampler_ms,
            "scoring_head": head_ms,
            "resampling": resample_ms,
            "total_cached_ms": ground_ms + sampler_ms + head_ms + resample_ms,
            "total_uncached_ms": ground_ms + modules["aerial_encoder"] + sampler_ms + head_ms + resample_ms,
            "frame_cached": frame_ms,
            "aerial_recomputed": recomputed,
            "score_peak_mib": score_peak,
            "peak_mib": peak,
        }
        scaling.append(row)
        if k == 0:
            modules.update(patch_sampler=sampler_ms, scoring_head=head_ms, resampling=resample_ms)

    return BenchResult(
        model=config.name,
        params_m=sum(p.numel() for p in net.parameters()) / 1e6,
        score_budget_mib=float(config.score_memory_budget_mib),
        score_chunk=score_chunk,
        device=str(device),
        threads=torch.get_num_threads(),
        load_avg=(load_before, os.getloadavg()[0]),
        repeats=repeats,
        warmup=warmup,
        particle_counts=counts,
        valid_cell_frac=float(bev.valid.float().mean()),
        modules_ms=modules,
        scaling=scaling,
        frame_per_frame_ms=frame_per_frame_ms,
        score_check_max_abs_diff=check,
        environment=environment(device),
    )


def environment(device: torch.device) -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": str(os.cpu_count()),
        "cuda_device": torch.cuda.get_device_name(device) if device.type == "cuda" else "",
    }


def _end_to_end(
    net: BevPatchNet,
    geomap: GeoMap,
    frame: Frame,
    n: int,
    device: torch.device,
    policy: str,
    repeats: int,
    warmup: int,
    seed: int,
) -> tuple[float, float, float]:
    """Median ms of observe + step, aerial crops encoded per timed frame, and the peak MiB of the timed frames."""
    model = LearnedObservationModel(net, geomap, device=device, cache_policy=policy)  # type: ignore[arg-type]
    pf = ParticleFilter(FilterConfig(num_particles=n), device, observation_model=model)
    generator = torch.Generator().manual_seed(seed)
    state = pf.init([0.0, 0.0, 0.0], generator)
    u = torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)  # 0.3 m ahead per frame
    holder = {"state": state}

    def step() -> None:
        s = holder["state"]
        observation = model.observe(frame, prior_log_weights=s.particles.log_weights)
        holder["state"], _ = pf.step(s, u, observation, generator)

    first_runs = max(warmup, 1) if policy == "reuse" else warmup  # "reuse": the first frame encodes a crop
    for _ in range(first_runs):
        step()
    before = model.cache.stats.computed
    timed: dict[str, float] = {}
    peak = peak_memory_mib(lambda: timed.setdefault("ms", median_ms(step, device, repeats, 0)), device)
    recomputed = (model.cache.stats.computed - before) / repeats
    return timed["ms"], recomputed, peak


_LABELS = {
    "ground_encoder": "Ground encoder",
    "bev_mapper": "BEV mapper",
    "bev_encoder": "BEV encoder",
    "aerial_encoder": "Aerial encoder",
    "patch_sampler": "Patch sampler",
    "scoring_head": "Scoring head",
    "resampling": "Resampling (+ jitter)",
}


@dataclass(frozen=True)
class TargetCheck:
    """One latency target and how the bench met it.

    Attributes:
        target: what is required, in words (e.g. "frame(N = 1024) ≤ 2 × frame(N = 128)").
        measured: the measured value(s), in words.
        status: "PASS", "MISS", "not measured" (the particle counts lack an N it needs) or "n/a" (the
            target is set for another model).
    """

    target: str
    measured: str
    status: str


def check_targets(result: BenchResult) -> list[TargetCheck]:
    """The targets (`TARGET_RATE` for `lite`, `TARGET_SCALING` for every model), checked on the
    end-to-end frame times with the aerial cache (`scaling[i]["frame_cached"]`)."""
    frame_ms = {int(row["num_particles"]): row["frame_cached"] for row in result.scaling}
    n_rate, min_hz = TARGET_RATE
    rate_target = f"`lite`: ≥ {min_hz:g} Hz end to end at N = {n_rate} (aerial cache)"
    if n_rate not in frame_ms:
        rate = TargetCheck(rate_target, "–", "not measured")
    else:
        hz = 1e3 / frame_ms[n_rate]
        status = ("PASS" if hz >= min_hz else "MISS") if result.model == "lite" else "n/a"
        rate = TargetCheck(rate_target, f"{hz:.2f} Hz ({frame_ms[n_rate]:.1f} ms)", status)
    n_low, n_high, factor = TARGET_SCALING
    scaling_target = f"frame(N = {n_high}) ≤ {factor:g} × frame(N = {n_low})"
    if n_low not in frame_ms or n_high not in frame_ms:
        scaling = TargetCheck(scaling_target, "–", "not measured")
    else:
        ratio = frame_ms[n_high] / frame_ms[n_low]
        scaling = TargetCheck(
            scaling_target,
            f"{ratio:.2f} × ({frame_ms[n_high]:.1f} / {frame_ms[n_low]:.1f} ms)",
            "PASS" if ratio <= factor else "MISS",
        )
    return [rate, scaling]


def format_markdown(result: BenchResult) -> str:
    """The result as a Markdown report (Table III layout, then the scaling with N)."""
    n0 = result.particle_counts[0]
    first = result.scaling[0]
    where = result.environment.get("cuda_device") or f"{result.environment.get('cpu_count')} CPUs"
    lines = [
        f"# bevpf bench: `{result.model}` ({result.params_m:.1f} M parameters)",
        "",
        f"Device {result.device} ({where}), {result.threads} torch threads, load average "
        f"{result.load_avg[0]:.2f} before / {result.load_avg[1]:.2f} after; median of {result.repeats} runs "
        f"after {result.warmup} warm-up runs; torch {result.environment.get('torch')}; scoring chunks of "
        f"{result.score_chunk} particles (budget {result.score_budget_mib:g} MiB"
        f"{', capped on CPU' if result.device.startswith('cpu') else ''}). Synthetic inputs "
        f"(ground plane, {100 * result.valid_cell_frac:.1f} % of BEV cells valid), random weights.",
        "",
        "## Targets",
        "",
        "| target | measured | status |",
        "|---|---|---|",
        *(f"| {t.target} | {t.measured} | **{t.status}** |" for t in check_targets(result)),
        "",
        f"## Per module, N = {n0} (cf. the paper's Table III)",
        "",
        "| module | ms | " + " | ".join(f"paper {k} ms" for k in PAPER_TABLE_III_MS) + " |",
        "|---|---:|" + "---:|" * len(PAPER_TABLE_III_MS),
    ]
    for key in MODULES:
        paper = " | ".join(
            f"{v[key]:.2f}" if key in v else "–" for v in PAPER_TABLE_III_MS.values()
        )
        lines.append(f"| {_LABELS[key]} | {result.modules_ms[key]:.1f} | {paper} |")
    paper_total = " | ".join(f"{v['total']:.2f}" for v in PAPER_TABLE_III_MS.values())
    lines += [
        f"| **Total, new aerial crop (sum)** | {first['total_uncached_ms']:.1f} | {paper_total} |",
        f"| **Total, aerial reused (sum)** | {first['total_cached_ms']:.1f} | – | – |",
        f"| End to end, new crop every frame (measured) | {result.frame_per_frame_ms:.1f} | – | – |",
        f"| End to end, aerial cache (measured) | {first['frame_cached']:.1f} | – | – |",
        "",
        f"Rates at N = {n0}: {1e3 / result.frame_per_frame_ms:.2f} Hz with a new crop every frame, "
        f"{1e3 / first['frame_cached']:.2f} Hz with the aerial cache.",
        "",
        "## Scaling with N",
        "",
        "| N | patch sampler ms | scoring head ms | resampling ms | frame (cached) ms | Hz | × N0 | crops/frame "
        "| scoring peak MiB | frame peak MiB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result.scaling:
        lines.append(
            f"| {row['num_particles']} | {row['patch_sampler']:.1f} | {row['scoring_head']:.1f} | "
            f"{row['resampling']:.2f} | {row['frame_cached']:.1f} | {1e3 / row['frame_cached']:.2f} | "
            f"{row['frame_cached'] / first['frame_cached']:.2f} | {row['aerial_recomputed']:.2f} | "
            f"{row['score_peak_mib']:.1f} | {row['peak_mib']:.1f} |"
        )
    lines += [
        "",
        f"Scores from the timed sampler + head agree with `BevPatchNet.score` to "
        f"{result.score_check_max_abs_diff:.1e}. 'frame' = `LearnedObservationModel.observe` + "
        "`ParticleFilter.step` (preprocessing, ground branch, aerial cache, scoring, filter); peaks = the "
        f"memory {result.repeats} calls of `BevPatchNet.score` and the timed cached frames add (CUDA: allocated "
        "tensors; CPU: growth of the peak resident set).",
        "",
    ]
    return "\n".join(lines)


def write_bench(result: BenchResult, out_dir: Path | str) -> tuple[Path, Path]:
    """Write `bench.json` (the result and its `check_targets`) and `bench.md` to `out_dir` (created);
    returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "bench.json"
    md_path = out / "bench.md"
    targets = [asdict(t) for t in check_targets(result)]
    json_path.write_text(json.dumps({**result.to_dict(), "targets": targets}, indent=2))
    md_path.write_text(format_markdown(result))
    return json_path, md_path


# --------------------------------------------------------------------------------------------------
# Module by module, several architectures side by side (`bevpf bench --per-module`)


