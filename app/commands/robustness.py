"""`bevpf robustness`: global initialisation and kidnap recovery over a dataset's routes
(`bevpf_core.localization.robustness`, files by `robustness_report`), and the search-time benchmark
(`search_bench`)."""

from __future__ import annotations

import argparse
import math
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

from app.commands.method_settings import METHOD_CONFIG, add_method_config_argument, apply_method_settings

if TYPE_CHECKING:
    from bevpf_core.config.schema import BevpfConfig
    from bevpf_core.localization.global_init import GlobalInitConfig
    from bevpf_core.localization.robustness import RobustnessWorld

NAME = "robustness"
HELP = "Robustness experiments: global initialisation from K frames, and kidnapping with recovery on and off."

EPILOG = """\
Experiments:
  global-init   for --starts start frames of every route and each K of --frames, search the whole map
                with K frames (no start pose), seed the particles at the modes and run the filter; the
                share of trials within 5 m of the truth after the K frames and after --horizon frames.
                --region-radius R searches a region instead: the 3-sigma disc (radius R) of a GPS-like
                fix drawn around the truth with sigma = R/3 per start (never centred on the truth); only
                the map tiles the regions need are encoded. --bench-map MAP times region searches on
                MAP instead (R default 500 m): at --bench-places discs, the first search (its tiles
                encoded) and its repeat; seconds per km2 (wall and CPU) and the peak resident set
  kidnap        track from the ground truth, then move every particle --jump-m metres in a random
                direction (--kidnaps per route) and run --within frames more, with recovery on and off;
                the recovery rate (within 5 m again, for 5 frames, within --within frames) and the time
                to recover (frames, log seconds, wall seconds)
  health        how far the localisation health (tracking / uncertain / lost, health.* thresholds) can be
                trusted: every route tracked from its ground truth (false "lost" per hour of tracked log),
                the kidnap trials with recovery off ("lost" shown within 5 frames of each kidnap?) and
                the global-init trials (K = --frames, default 1); the share of frames more than 5 m off
                that are shown "lost"

--manifest is a dataset (dataset.yaml or its folder, docs/datasets.md); each route is read with its
own source config and runs on its own map. Each map's aerial features are encoded once (tiles of the
network's crop): whole for whole-map searches and kidnap, else only the tiles the regions need, kept
under --tile-cache-mb between searches. Routes: the recordings of --splits (default: seen_test and
unseen_test where the dataset has them), narrowed to --routes (which must lie in those splits, as in
`bevpf eval`).

Config: the checkpoint's filter settings (its learned tau_s) over configs/filter/default.yaml, or
--filter; configs/map/default.yaml; then --set overrides: section.key=VALUE for the filter
(filter.num_particles=256), and for the two sections of these
experiments, global_init.* (yaw_bins, search_stride, top_k, nms_radius_m, refine_xy_m, refine_steps,
num_particles, sigma_xy_m, sigma_yaw_rad, mode_temperature, tile_px, overlap_px) and recovery.*
(warmup_frames, baseline_rate, score_drop_z, min_score_drop, min_score_std, min_ess_frac,
max_spread_m, patience_frames, cooldown_frames, action global|spread, reinject_frac, search_radius_m,
search_frames, spread_sigma_xy_m, spread_sigma_yaw_rad). Then the bevpf method's own settings, as
`bevpf eval` gives them to its bevpf runs: configs/methods/default.yaml (or --method-config), under
--set (a --set key wins over theirs); the settings applied are printed. --frames sets the K
of global-init (a list) and recovery.search_frames of kidnap (one value).

Writes to OUT: global_init.json/.md/.png or kidnap.json/.md/.png (trials, the table per split, error
against frame), search_bench.json/.md, or health.json/.md, and prints the table.

Examples:
  bevpf robustness global-init --manifest /tmp/demo_world/dataset.yaml --model models/lite_demo.pt \\
      --frames 1,3,5 --threads 1 --out runs/global_init
  bevpf robustness global-init --manifest /tmp/demo_world/dataset.yaml --region-radius 500 \\
      --splits unseen_test --frames 3 --out runs/global_init_region
  bevpf robustness global-init --manifest /tmp/demo_world/dataset.yaml --bench-map big_100km2.tif \\
      --region-radius 500 --frames 3 --threads 2 --out runs/search_time
  bevpf robustness kidnap --manifest /tmp/demo_world/dataset.yaml --model models/lite_demo.pt \\
      --set recovery.search_radius_m=150 --threads 1 --out runs/kidnap
  bevpf robustness health --manifest /tmp/demo_world/dataset.yaml --splits train,seen_test,unseen_test \\
      --kidnaps 5 --starts 3 --threads 1 --out runs/health
"""

EXPERIMENTS = ("global-init", "kidnap", "health")
METHOD = "bevpf"
"""The method every experiment runs (`RobustnessWorld.stepper`): its own settings of --method-config apply."""
SPLITS = ("seen_test", "unseen_test")


def _names(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frame counts such as 1,3,5, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"frame counts must be ≥ 1, got {text!r}")
    return counts


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("experiment", choices=EXPERIMENTS, help="which experiment")
    parser.add_argument("--manifest", required=True, type=Path, metavar="DATASET",
                        help="the dataset.yaml (or its folder)")
    parser.add_argument("--model", type=Path, default=None, metavar="CKPT",
                        help="network checkpoint (default: models/lite_demo.pt on a synthetic world, else "
                             "models/lite_real.pt)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument("--routes", type=_names, default=None, metavar="R1,R2,...",
                        help="only these recordings of --splits (default: all of them)")
    parser.add_argument("--splits", type=_names, default=None, metavar="S1,S2,...",
                        help=f"route splits (default: those of {','.join(SPLITS)} the dataset has)")
    parser.add_argument("--frames", type=_counts, default=None, metavar="K[,K2,...]",
                        help="global-init: frames per search, compared (default 1,3,5); "
                             "kidnap: frames the recovery search uses (default: recovery.search_frames)")
    parser.add_argument("--starts", type=int, default=3, metavar="N",
                        help="global-init: start frames per route (default: %(default)s)")
    parser.add_argument("--horizon", type=int, default=30, metavar="F",
                        help="global-init: frames from the start to the second check (default: %(default)s)")
    parser.add_argument("--kidnaps", type=int, default=3, metavar="N",
                        help="kidnap: kidnaps per route (default: %(default)s)")
    parser.add_argument("--jump-m", type=float, default=50.0, metavar="M",
                        help="kidnap: distance the particles are moved (default: %(default)s)")
    parser.add_argument("--within", type=int, default=60, metavar="T",
                        help="kidnap: frames after the kidnap a recovery may take (default: %(default)s)")
    parser.add_argument("--region-radius", type=float, default=None, metavar="M",
                        help="global-init: search the 3-sigma disc of this radius of a GPS-like prior drawn around "
                             "the truth (default: the whole map; with --bench-map: 500)")
    parser.add_argument("--bench-map", type=Path, default=None, metavar="MAP",
                        help="global-init: time region searches on this orthophoto (frames of the first route) "
                             "instead of running the trials")
    parser.add_argument("--bench-places", type=int, default=3, metavar="N",
                        help="--bench-map: discs searched, each twice (default: %(default)s)")
    parser.add_argument("--tile-cache-mb", type=float, default=None, metavar="MIB",
                        help="global-init: byte budget of the map tiles kept between searches (default: 256)")
    parser.add_argument("--filter", default=None, metavar="CFG",
                        help="filter config: a name in configs/filter/ or a YAML file (default: the paper's "
                             "defaults with the checkpoint's own settings)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. filter.tau_s=0.05 or recovery.reinject_frac=0.7 (repeatable)")
    add_method_config_argument(parser)
    parser.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N", help="device (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the filter and the kidnap directions (default: 0)")
    parser.add_argument("--threads", type=int, default=None, metavar="N", help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-plot", action="store_true", help="do not draw the figure")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def _command_line(args: argparse.Namespace) -> str:
    parts = ["bevpf", "robustness", args.experiment, "--manifest", str(args.manifest), "--model", str(args.model)]
    if args.filter is not None:
        parts += ["--filter", args.filter]
    for item in args.overrides:
        parts += ["--set", item]
    if args.method_config != METHOD_CONFIG:
        parts += ["--method-config", args.method_config]
    if args.splits is not None:
        parts += ["--splits", ",".join(args.splits)]
    if args.routes:
        parts += ["--routes", ",".join(args.routes)]
    if args.frames:
        parts += ["--frames", ",".join(str(k) for k in args.frames)]
    if args.experiment == "health":
        parts += ["--starts", str(args.starts), "--horizon", str(args.horizon), "--kidnaps", str(args.kidnaps),
                  "--jump-m", f"{args.jump_m:g}", "--within", str(args.within)]
    elif args.experiment == "global-init":
        if args.bench_map is not None:
            parts += ["--bench-map", str(args.bench_map), "--bench-places", str(args.bench_places)]
        else:
            parts += ["--starts", str(args.starts), "--horizon", str(args.horizon)]
        if args.region_radius is not None:
            parts += ["--region-radius", f"{args.region_radius:g}"]
        if args.tile_cache_mb is not None:
            parts += ["--tile-cache-mb", f"{args.tile_cache_mb:g}"]
    else:
        parts += ["--kidnaps", str(args.kidnaps), "--jump-m", f"{args.jump_m:g}", "--within", str(args.within)]
    parts += ["--seed", str(args.seed), "--device", args.device, "--out", str(args.out)]
    if args.threads is not None:
        parts += ["--threads", str(args.threads)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from app.commands.eval import reject_source_overrides
    from app.commands.run import parse_device, resolve_config
    from app.paths import config_dir
    from bevpf_core.data.dataset import load_dataset

    if not args.manifest.exists():
        raise FileNotFoundError(f"--manifest {args.manifest}: no such file")
    if args.model is None:
        from app.models import default_model

        args.model = default_model(dataset=args.manifest)
    if not args.model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such checkpoint")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be ≥ 1, got {args.threads}")
    for name in ("starts", "horizon", "kidnaps", "within"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be ≥ 1, got {getattr(args, name)}")
    if not args.jump_m > 0:
        raise ValueError(f"--jump-m must be positive, got {args.jump_m}")
    if args.region_radius is not None and not (math.isfinite(args.region_radius) and args.region_radius > 0):
        raise ValueError(f"--region-radius must be a finite number > 0, got {args.region_radius}")
    if args.tile_cache_mb is not None and not (math.isfinite(args.tile_cache_mb) and args.tile_cache_mb >= 0):
        raise ValueError(f"--tile-cache-mb must be a finite number ≥ 0, got {args.tile_cache_mb}")
    if args.bench_places < 1:
        raise ValueError(f"--bench-places must be ≥ 1, got {args.bench_places}")
    if args.experiment != "global-init" and (args.region_radius is not None or args.bench_map is not None):
        raise ValueError("--region-radius and --bench-map are options of global-init")
    if args.bench_map is not None and not args.bench_map.is_file():
        raise FileNotFoundError(f"--bench-map {args.bench_map}: no such file")
    if args.experiment == "kidnap" and args.frames is not None and len(args.frames) != 1:
        raise ValueError(f"--frames for kidnap is the recovery search's frame count: one value, got {list(args.frames)}")
    device = parse_device(args.device)
    dataset = load_dataset(args.manifest)
    reject_source_overrides(args.overrides)
    map_path = dataset.map_path(dataset.recordings[0].map)  # each route runs on its own map (RobustnessWorld)
    config = resolve_config(argparse.Namespace(log=None, map=map_path, source="default", overrides=args.overrides,
                                               filter=args.filter, model=args.model))
    config, applied = apply_method_settings(config, METHOD, args.method_config, args.overrides)
    if applied:
        print(applied)
    search, recovery = config.global_init, config.recovery
    if args.experiment == "kidnap" and args.frames is not None:
        recovery = recovery.model_copy(update={"search_frames": args.frames[0]})

    import torch

    from bevpf_core.localization import robustness, robustness_report
    from bevpf_core.localization.feature_cache import DEFAULT_TILE_CACHE_MB
    from bevpf_core.localization.runner import load_network

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    net, config = load_network(args.model, config, device)
    regions_only = args.experiment == "global-init" and (args.region_radius is not None or args.bench_map is not None)
    world = robustness.RobustnessWorld.open(
        args.manifest, net, splits=args.splits, routes=args.routes, device=device, search=search,
        sources_dir=config_dir() / "sources", map_config=config.map, whole_maps=not regions_only,
        tile_cache_mb=DEFAULT_TILE_CACHE_MB if args.tile_cache_mb is None else args.tile_cache_mb,
        progress=not args.quiet,
    )
    command = _command_line(args)
    if args.bench_map is not None:
        written = _search_bench(args, world, config, search, device, command)
        table = written["search_bench.md"]
    elif args.experiment == "global-init":
        spec = robustness.GlobalInitSpec(
            frame_counts=args.frames or (1, 3, 5), starts_per_route=args.starts, horizon_frames=args.horizon,
            seed=args.seed, region_radius_m=args.region_radius,
        )
        report = robustness.run_global_init(world, spec, config, search, progress=not args.quiet)
        written = robustness_report.write_global_init_report(report, args.out, command=command, plot=not args.no_plot)
        table = written["global_init.md"]
    elif args.experiment == "health":
        from bevpf_core.localization import health_eval

        spec = health_eval.HealthEvalSpec(
            kidnap=robustness.KidnapSpec(kidnaps_per_route=args.kidnaps, jump_m=args.jump_m,
                                         recover_within=args.within, seed=args.seed),
            global_init=robustness.GlobalInitSpec(frame_counts=args.frames or (1,), starts_per_route=args.starts,
                                                  horizon_frames=args.horizon, seed=args.seed),
            seed=args.seed,
        )
        report = health_eval.run_health_eval(world, spec, config, recovery, search, progress=not args.quiet)
        written = health_eval.write_health_report(report, args.out, command=command)
        table = written["health.md"]
    else:
        spec = robustness.KidnapSpec(
            kidnaps_per_route=args.kidnaps, jump_m=args.jump_m, recover_within=args.within, seed=args.seed
        )
        report = robustness.run_kidnap(world, spec, config, recovery, search, progress=not args.quiet)
        written = robustness_report.write_kidnap_report(report, args.out, command=command, plot=not args.no_plot)
        table = written["kidnap.md"]
    print(table.read_text(), end="")
    print(f"-> {args.out} ({', '.join(sorted(written))})")
    return 0


def _search_bench(
    args: argparse.Namespace, world: RobustnessWorld, config: BevpfConfig, search: GlobalInitConfig, device: str,
    command: str,
) -> dict[str, Path]:
    """`--bench-map`: region searches on the map with K frames from the middle of the first route."""
    from bevpf_core.geo.geomap import GeoMap
    from bevpf_core.localization import search_bench
    from bevpf_core.localization.feature_cache import DEFAULT_TILE_CACHE_MB

    route = world.routes[0]
    k = args.frames[0] if args.frames else search.frames
    log, first, stop = world.open_log(route)
    try:
        start = max(first, (first + stop - k) // 2)
        frames = [log[i] for i in range(start, min(start + k, stop))]
    finally:
        if hasattr(log, "close"):
            log.close()
    geomap = GeoMap.from_config(config.map.model_copy(update={"path": args.bench_map}))
    bench = search_bench.run_search_bench(
        world.view(route).net, geomap, frames, radius_m=args.region_radius or 500.0, places=args.bench_places,
        search=search, device=device, map_path=str(args.bench_map),
        tile_cache_mb=DEFAULT_TILE_CACHE_MB if args.tile_cache_mb is None else args.tile_cache_mb,
        progress=not args.quiet,
    )
    return search_bench.write_search_bench(bench, args.out, command=command)
