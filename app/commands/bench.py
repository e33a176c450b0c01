"""`bevpf bench`: per-module latency of the localizer (the paper's Table III) and its scaling with N."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

NAME = "bench"
HELP = "Per-module latency (Table III), end-to-end frame time, peak memory and scaling with the particle count."

EPILOG = """\
Times the ground encoder, BEV mapper, BEV encoder, aerial encoder, patch sampler, scoring head and
resampling on synthetic inputs of the model's sizes (random weights: latency does not depend on
them), and a whole frame end to end (observe + filter step) with the aerial feature cache and with a
new aerial crop every frame. Medians of --repeats runs after --warmup runs; CUDA is synchronised
around every timed call. Run it on a quiet machine: the load average is recorded.

Writes OUT/bench.json and OUT/bench.md and prints the Markdown, which opens with the latency targets
(PASS / MISS): `lite` at ≥ 5 Hz end to end with N = 128 on the aerial cache, and a frame with N = 1024
costing at most 2× one with N = 128 (measure both N to check them).

With --per-module, compares architectures instead (--model takes a comma-separated list): each
one's ground encoder, lift-splat, BEV encoder, aerial encoder and patch sampler + scoring head (per
N of --particles) on the same inputs, with time, peak memory and parameters, written to
OUT/modules_<first model>.json / .md (no end-to-end frames, no targets).

Examples:
  bevpf bench --model lite --particles 128,512,1024,2048,8192 --threads 1
  bevpf bench --per-module --model paper,paper_fast --particles 128 --threads 1 --out docs/results/bench
  bevpf bench --model paper --device cuda --particles 128,512,2048,8192 --out runs/bench_paper
  bevpf bench --map-km2 1,10,100 --out docs/results/bench      # map size: open, frame, console
"""


def _counts(text: str) -> list[int]:
    try:
        counts = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected particle counts such as 128,512, got {text!r}") from None
    if not counts or any(n <= 0 for n in counts):
        raise argparse.ArgumentTypeError(f"particle counts must be positive, got {text!r}")
    return counts


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--model", default="lite", metavar="lite|paper|paper_fast|PATH.yaml",
                        help="registered architecture or a model config YAML; with --per-module a comma-separated "
                             "list of them (default: %(default)s)")
    parser.add_argument("--per-module", action="store_true",
                        help="compare the --model architectures stage by stage (OUT/modules_<first>.md)")
    parser.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N", help="device (default: %(default)s)")
    parser.add_argument("--particles", type=_counts, default=[128, 512, 1024, 2048, 8192], metavar="N1,N2,...",
                        help="particle counts (default: 128,512,1024,2048,8192)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (default: %(default)s)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs before (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--score-budget-mib", type=float, default=None, metavar="MIB",
                        help="working memory of one chunk of particle scoring (default: the model config's; "
                             "on CPU it is capped further to cache-sized chunks, which measured fastest)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and inputs (default: 0)")
    parser.add_argument("--out", type=Path, default=Path("bench"), metavar="DIR",
                        help="output folder (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="print only the Markdown")
    parser.add_argument("--map-km2", type=_areas, default=None, metavar="A1,A2,...",
                        help="instead of the networks: how opening a map, the filter's frame time and the console "
                             "scale with map area, on procedural maps of these areas (km², e.g. 1,10,100; made "
                             "once, cached); writes OUT/bench_map_scale.md")
    parser.set_defaults(func=run)


def _areas(text: str) -> list[float]:
    try:
        areas = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected areas in km² like 1,10,100, got {text!r}") from None
    if not areas or any(not (0 < a < 1e5) for a in areas):
        raise argparse.ArgumentTypeError(f"areas must be positive km² below 100 000, got {text!r}")
    return areas


def run_map_scale(args: argparse.Namespace) -> int:
    from app.scale_bench import format_map_scale, run_map_scale_bench, write_map_scale

    say = (lambda _: None) if args.quiet else (lambda message: print(f"  {message}", flush=True))
    before = os.getloadavg()[0]
    rows = run_map_scale_bench(args.map_km2, say=say)
    header = (
        f"# bevpf bench --map-km2 {','.join(f'{a:g}' for a in args.map_km2)}\n\n"
        f"{os.cpu_count()} CPUs, no GPU used; load average {before:.2f} before / {os.getloadavg()[0]:.2f} after. "
        f"Procedural 0.3 m/px JPEG COGs centred on the demo world; open: median of 3 fresh processes; frame: "
        f"median ms per frame of `bevpf run` over the demo recording's first {rows[0].frames} frames on the map, "
        "one torch thread, `lite_demo.pt`, the lower of two runs; load: bytes a headless Chromium (1600 × 1000) received until 6 s "
        "after the map view appeared; console peak RSS: VmHWM of the `bevpf console` process after 20 s of "
        "playing at 10× and a zoom into the map (docs/maps.md, `app/scale_bench.py`)."
    )
    md_path, json_path = write_map_scale(rows, args.out, header=header)
    print(format_map_scale(rows))
    print(f"written: {md_path}, {json_path}")
    return 0


def _model(spec: str, score_budget_mib: float | None):
    """A registered model name or the `ModelConfig` of a YAML file, with the scoring budget overridden."""
    from bevpf_core.config import ConfigError, ModelConfig
    from bevpf_core.config.loader import load_section
    from bevpf_core.networks.model import MODEL_CONFIGS, model_config

    if spec in MODEL_CONFIGS:
        model = spec
    elif Path(spec).suffix in (".yaml", ".yml"):
        model = load_section(Path(spec), ModelConfig)
    else:
        known = ", ".join(sorted(MODEL_CONFIGS))
        raise ConfigError(f"--model {spec!r}: not a registered model ({known}) or a YAML file")
    if score_budget_mib is not None:
        base = model_config(model) if isinstance(model, str) else model
        model = base.model_copy(update={"score_memory_budget_mib": score_budget_mib})
    return model


def run(args: argparse.Namespace) -> int:
    if args.map_km2 is not None:
        return run_map_scale(args)
    from app.commands.run import parse_device
    from bevpf_core.localization.bench import format_markdown, run_bench, write_bench

    if args.score_budget_mib is not None and not args.score_budget_mib > 0:
        raise ValueError(f"--score-budget-mib must be positive, got {args.score_budget_mib}")
    if args.repeats < 1 or args.warmup < 0:
        raise ValueError(f"--repeats must be ≥ 1 and --warmup ≥ 0, got {args.repeats} and {args.warmup}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be ≥ 1, got {args.threads}")
    device = parse_device(args.device)
    progress = None if args.quiet else (lambda message: print(f"  timing {message} ...", flush=True))
    if args.per_module:
        return run_per_module(args, device, progress)
    model = _model(args.model, args.score_budget_mib)
    result = run_bench(
        model,
        device=device,
        particle_counts=args.particles,
        repeats=args.repeats,
        warmup=args.warmup,
        threads=args.threads,
        seed=args.seed,
        progress=progress,
    )
    json_path, md_path = write_bench(result, args.out)
    print(format_markdown(result))
    print(f"written: {json_path}, {md_path}")
    return 0


def run_per_module(args: argparse.Namespace, device, progress) -> int:
    from bevpf_core.localization.module_bench import format_module_markdown, run_module_bench, write_module_bench

    specs = [spec.strip() for spec in args.model.split(",") if spec.strip()]
    if not specs:
        raise ValueError(f"--model {args.model!r}: name at least one model")
    result = run_module_bench(
        [_model(spec, args.score_budget_mib) for spec in specs],
        device=device,
        particle_counts=args.particles,
        repeats=args.repeats,
        warmup=args.warmup,
        threads=args.threads,
        seed=args.seed,
        progress=progress,
    )
    json_path, md_path = write_module_bench(result, args.out)
    print(format_module_markdown(result))
    print(f"written: {json_path}, {md_path}")
    return 0
