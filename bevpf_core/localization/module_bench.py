"""Per-module timing of BEV-Patch-PF architectures side by side (`bevpf bench --per-module`).

`run_module_bench(models, ...)` (`bevpf bench --per-module`) compares architectures side by side, module by
module on the same synthetic frame and crop: the ground encoder, the lift-splat (BEV mapper), the BEV
encoder, the aerial encoder and the patch sampler + scoring head together (`BevPatchNet.score`, per N),
each with its median time, the peak memory one call adds and its parameters; `write_module_bench` writes
`modules_<first model>.json` / `.md`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevpf_core.config.model import ModelConfig
from bevpf_core.localization.bench import bench_frame, environment, median_ms, sync_device, synthetic_map
from bevpf_core.localization.feature_cache import crop_tensor
from bevpf_core.localization.observation import prepare_ground_input
from bevpf_core.networks.model import BevOutput, build_model, model_config
from bevpf_core.networks.patch_sampler import feature_transform

__all__ = ["MODULE_STAGES", "ModuleBench", "ModuleBenchResult", "cpu_tensor_peak_bytes", "format_module_markdown",
           "run_module_bench", "tensor_peak_mib", "write_module_bench"]

MODULE_STAGES = ("ground_encoder", "lift_splat", "bev_encoder", "aerial_encoder", "sampler_scoring")
"""The stages `run_module_bench` times; "sampler_scoring" is timed once per particle count."""


_STAGE_LABELS = {
    "ground_encoder": "Ground encoder",
    "lift_splat": "Lift-splat (BEV mapper)",
    "bev_encoder": "BEV encoder",
    "aerial_encoder": "Aerial encoder",
    "sampler_scoring": "Patch sampler + scoring head",
}


_STAGE_PARAMETERS = {
    "ground_encoder": "ground_encoder",
    "lift_splat": "bev_mapper",
    "bev_encoder": "bev_encoder",
    "aerial_encoder": "aerial_encoder",
}


@dataclass
class ModuleBench:
    """One architecture's stages (milliseconds, MiB, millions of parameters).

    Attributes:
        model: the architecture's name; config: its `ModelConfig` (JSON form).
        params_m: parameters per stage (the sampler and head have none) and "total".
        ms: median ms per stage; "sampler_scoring" is keyed "sampler_scoring@N" per particle count.
        peak_mib: the peak memory of the tensors one call of each stage allocates, keyed as `ms`
            (`tensor_peak_mib`).
        lifted_points: points the BEV mapper lifts per frame (H·W of its feature grid).
        valid_cell_frac: share of BEV cells with lifted points.
    """

    model: str
    config: dict[str, Any]
    params_m: dict[str, float]
    ms: dict[str, float]
    peak_mib: dict[str, float]
    lifted_points: int
    valid_cell_frac: float


@dataclass
class ModuleBenchResult:
    """What `run_module_bench` measured.

    Attributes:
        models: one `ModuleBench` per architecture, in the order asked.
        particle_counts: the N of the sampler + scoring stage.
        device, threads, load_avg, repeats, warmup, environment: as `BenchResult`.
    """

    models: list[ModuleBench]
    particle_counts: list[int]
    device: str
    threads: int
    load_avg: tuple[float, float]
    repeats: int
    warmup: int
    environment: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)





@contextlib.contextmanager
def _stderr_to_devnull() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null for the block (C++ logging bypasses `sys.stderr`)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def tensor_peak_mib(fn: Callable[[], Any], device: torch.device) -> tuple[Any, float]:
    """Run `fn` once: its result and the peak memory of the tensors it allocates, MiB.

    CUDA: the peak of `max_memory_allocated` above what was allocated before. CPU: the profiler's
    allocation and free events replayed in time order (what the process's resident set cannot show
    once the allocator holds freed memory); tensors allocated before the call are not counted.
    """
    if device.type == "cuda":
        sync_device(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        out = fn()
        sync_device(device)
        return out, (torch.cuda.max_memory_allocated(device) - base) / 2**20
    out, peak = cpu_tensor_peak_bytes(fn)
    return out, peak / 2**20


def cpu_tensor_peak_bytes(fn: Callable[[], Any]) -> tuple[Any, int]:
    """Run `fn` once: its result and the peak of the CPU tensor memory it allocates, bytes (the
    profiler's allocation and free events replayed in time order; tensors allocated before the call
    are not counted)."""
    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True)
    with _stderr_to_devnull():  # the profiler's C++ side logs each start and stop on fd 2
        prof.start()
    try:
        out = fn()
    finally:
        with _stderr_to_devnull():
            prof.stop()
    events = sorted(
        (e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]" and e.device_type().name == "CPU"),
        key=lambda e: e.start_ns(),
    )
    current = highest = 0
    for event in events:
        current += event.nbytes()
        highest = max(highest, current)
    return out, highest


def _bench_modules(
    config: ModelConfig,
    counts: Sequence[int],
    device: torch.device,
    repeats: int,
    warmup: int,
    seed: int,
    say: Callable[[str], None],
) -> ModuleBench:
    """Time and measure every stage of one architecture on `bench_frame` and a crop of `_bench_map`."""
    config = config.model_copy(update={"ground_weights_path": None, "aerial_weights_path": None})
    with torch.random.fork_rng(devices=[]):  # module construction draws from the global generator
        torch.manual_seed(seed)
        net = build_model(config).to(device).eval()
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    frame = bench_frame(rng)
    geomap = synthetic_map(config.aerial_crop_px, 0.3, rng)
    ms: dict[str, float] = {}
    peak: dict[str, float] = {}

    def measure(key: str, fn: Callable[[], Any]) -> Any:
        say(f"{config.name}: {key}")
        ms[key] = median_ms(fn, device, repeats, warmup)
        out, peak[key] = tensor_peak_mib(fn, device)
        return out

    with torch.inference_mode():
        ground = prepare_ground_input(frame, config.ground_image_px, device)
        res = torch.tensor([geomap.res_m_per_px], device=device)
        image_hw = tuple(ground.rgb.shape[-2:])
        features = measure("ground_encoder", lambda: net.ground_encoder(ground.rgb))
        bev_grid, valid = measure(
            "lift_splat",
            lambda: net.bev_mapper(features, ground.depth_m, ground.K, ground.T_robot_camera, res, image_hw),
        )
        G, C_logits, log_sigma2 = measure("bev_encoder", lambda: net.bev_encoder(bev_grid, valid))
        bev = BevOutput(G=G, C_logits=C_logits, valid=valid, log_sigma2=log_sigma2, res_m_per_px=res)
        crop = geomap.crop(np.zeros(2), config.aerial_crop_px)
        crop_rgb = crop_tensor(crop, device)
        F_aerial = measure("aerial_encoder", lambda: net.encode_aerial(crop_rgb))
        T_local_feat = feature_transform(torch.from_numpy(crop.T_local_crop)).to(device)
        for n in counts:
            poses = torch.cat(
                [3.0 * torch.randn(n, 2, generator=generator), (math.pi / 18) * torch.randn(n, 1, generator=generator)],
                dim=1,
            ).to(device)
            measure(f"sampler_scoring@{n}", lambda poses=poses: net.score(bev, F_aerial, poses, T_local_feat))
    params = {
        stage: sum(p.numel() for p in getattr(net, module).parameters()) / 1e6
        for stage, module in _STAGE_PARAMETERS.items()
    }
    params["total"] = sum(p.numel() for p in net.parameters()) / 1e6
    side = config.ground_image_px // config.ground_feature_stride * config.lift_upsample
    return ModuleBench(
        model=config.name,
        config=config.model_dump(mode="json"),
        params_m=params,
        ms=ms,
        peak_mib=peak,
        lifted_points=side * side,
        valid_cell_frac=float(valid.float().mean()),
    )


def run_module_bench(
    models: Sequence[str | ModelConfig],
    *,
    device: torch.device | str = "cpu",
    particle_counts: Sequence[int] = (128,),
    repeats: int = 5,
    warmup: int = 2,
    threads: int | None = None,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> ModuleBenchResult:
    """Time each stage (`MODULE_STAGES`) of each architecture on the same synthetic frame and crop.

    Args:
        models: registered names ("paper", "paper_fast", ...) or `ModelConfig`s; random weights (latency
            does not depend on them), built from `seed` each.
        device: "cpu" or a CUDA device.
        particle_counts: the N of the sampler + scoring stage.
        repeats, warmup, threads, seed, progress: as `run_bench`.

    Returns:
        The `ModuleBenchResult`.
    """
    if not models:
        raise ValueError("run_module_bench needs at least one model")
    if not particle_counts or any(int(n) <= 0 for n in particle_counts):
        raise ValueError(f"particle_counts must be positive integers, got {list(particle_counts)}")
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be ≥ 1 and warmup ≥ 0, got {repeats} and {warmup}")
    device = torch.device(device)
    if threads is not None:
        torch.set_num_threads(int(threads))
    say = progress or (lambda message: None)
    counts = [int(n) for n in particle_counts]
    load_before = os.getloadavg()[0]
    benches = [
        _bench_modules(model_config(m) if isinstance(m, str) else m, counts, device, repeats, warmup, seed, say)
        for m in models
    ]
    return ModuleBenchResult(
        models=benches,
        particle_counts=counts,
        device=str(device),
        threads=torch.get_num_threads(),
        load_avg=(load_before, os.getloadavg()[0]),
        repeats=repeats,
        warmup=warmup,
        environment=environment(device),
    )


_ARCHITECTURE_FIELDS = (
    "lift_upsample", "lift_weight_net", "bev_residual_blocks", "bev_attention_blocks", "bev_positional_encoding",
    "upernet_pooling",
)


def format_module_markdown(result: ModuleBenchResult) -> str:
    """The result as Markdown: one row per stage, time and peak memory per architecture, and each stage's
    time relative to the first architecture's."""
    names = [m.model for m in result.models]
    first = result.models[0]
    where = result.environment.get("cuda_device") or f"{result.environment.get('cpu_count')} CPUs"
    keys = [*MODULE_STAGES[:-1], *(f"sampler_scoring@{n}" for n in result.particle_counts)]

    def label(key: str) -> str:
        stage, _, n = key.partition("@")
        return _STAGE_LABELS[stage] + (f", N = {n}" if n else "")

    ms_cols = " | ".join(f"`{n}` ms" for n in names)
    ratio_cols = " | ".join(f"`{n}` ÷ `{first.model}`" for n in names[1:])
    peak_cols = " | ".join(f"`{n}` peak MiB" for n in names)
    header = f"| stage | {ms_cols} | " + (f"{ratio_cols} | " if ratio_cols else "") + f"{peak_cols} |"
    columns = 1 + 2 * len(names) + len(names) - 1
    lines = [
        f"# bevpf bench --per-module: {', '.join(f'`{n}`' for n in names)}",
        "",
        (
            f"Device {result.device} ({where}), {result.threads} torch threads, load average "
            f"{result.load_avg[0]:.2f} before / {result.load_avg[1]:.2f} after; median of {result.repeats} runs "
            f"after {result.warmup} warm-up runs; torch {result.environment.get('torch')}. The same synthetic "
            "frame (ground plane, `bench_frame`) and aerial crop for every architecture; random weights. Peak = "
            "the peak of the tensors one call allocates (CUDA: allocator statistics; CPU: profiler events)."
        ),
        "",
        "## Per stage",
        "",
        header,
        "|---|" + "---:|" * (columns - 1),
    ]
    for key in keys:
        row = [f"{m.ms[key]:.1f}" for m in result.models]
        ratios = [f"{m.ms[key] / first.ms[key]:.2f} ×" for m in result.models[1:]]
        peaks = [f"{m.peak_mib[key]:.1f}" for m in result.models]
        lines.append(f"| {label(key)} | " + " | ".join(row + ratios + peaks) + " |")
    n0 = result.particle_counts[0]
    totals = [sum(m.ms[k] for k in MODULE_STAGES[:-1]) + m.ms[f"sampler_scoring@{n0}"] for m in result.models]
    total_row = [f"{t:.1f}" for t in totals] + [f"{t / totals[0]:.2f} ×" for t in totals[1:]]
    lines.append(f"| **Sum, new aerial crop, N = {n0}** | " + " | ".join(total_row) + " |" + " |" * len(names))
    lines += [
        "",
        "## Architectures",
        "",
        "| | " + " | ".join(f"`{n}`" for n in names) + " |",
        "|---|" + "---|" * len(names),
        *(f"| `{f}` | " + " | ".join(str(m.config[f]) for m in result.models) + " |" for f in _ARCHITECTURE_FIELDS),
        "| lifted points per frame | " + " | ".join(f"{m.lifted_points:,}" for m in result.models) + " |",
        "| valid BEV cells | " + " | ".join(f"{100 * m.valid_cell_frac:.1f} %" for m in result.models) + " |",
        *(
            f"| parameters (M): {_STAGE_LABELS[stage]} | "
            + " | ".join(f"{m.params_m[stage]:.3f}" for m in result.models)
            + " |"
            for stage in _STAGE_PARAMETERS
        ),
        "| parameters (M): total | " + " | ".join(f"{m.params_m['total']:.2f}" for m in result.models) + " |",
        "",
    ]
    return "\n".join(lines)


def write_module_bench(result: ModuleBenchResult, out_dir: Path | str) -> tuple[Path, Path]:
    """Write `modules_<first model>.json` and `.md` to `out_dir` (created); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"modules_{result.models[0].model}"
    json_path = out / f"{stem}.json"
    md_path = out / f"{stem}.md"
    json_path.write_text(json.dumps(result.to_dict(), indent=2))
    md_path.write_text(format_module_markdown(result))
    return json_path, md_path
