"""`bevpf run`: localize a recorded log on an orthophoto (`bevpf_core.localization.localize`)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from app.commands.method_settings import add_method_config_argument, apply_method_settings

NAME = "run"
HELP = "Localize a recorded log on an aerial orthophoto (BEV-Patch-PF or a baseline); write the trajectory."

EPILOG = """\
Methods:
  bevpf           the particle filter with the learned BEV-patch observation model (needs --model)
  retrieval       the particle filter with pooled-descriptor retrieval on the same features (needs --model)
  dead_reckoning  odometry alone from the start pose
  gps             the log's GPS fixes (frames without a fix get no row)

--init:
  gt              the ground-truth pose of the first frame (default)
  X,Y,THETA       UTM easting and northing in metres (the map's zone) and the heading in radians,
                  counter-clockwise from east, e.g. --init 603061.07,4478917.65,-2.1177
  global          no pose known: search the whole map from the first global_init.frames frames
                  (default 3) and start the particles at the best modes (bevpf only)

--recovery: detect a lost track (score drop, spread; config section "recovery") and re-inject
particles from a global search (bevpf only; encodes the whole map's features once).

Config: the filter settings the checkpoint carries (its learned tau_s) over configs/filter/default.yaml,
or configs/filter/<--filter>.yaml when given; configs/map/default.yaml, the source config (--source), then
--set overrides (section.key=VALUE, YAML values), e.g. --set filter.num_particles=512. Then the method's
own settings, as `bevpf eval` gives them to its runs: configs/methods/default.yaml (or --method-config),
e.g. the retrieval filter's own tau_s, under --set (a --set key wins over theirs); the settings
applied are printed. The network's architecture is the checkpoint's; only
model.score_normalization and model.score_memory_budget_mib may be overridden. --map defaults to the
map named in the log's sidecar (<log>.yaml).

Writes to OUT: trajectory.csv (written as it runs: t, x, y, theta in UTM, covariance, ess, alpha,
sigma2, crop_x, crop_y), config.yaml (the resolved config), run.yaml (these arguments),
trajectory.png (estimate, ground truth and dead reckoning on the orthophoto) and summary.json (ATE,
median timings, aerial-cache counters). Prints the ATE when the log has ground truth.

Examples:
  bevpf run --log /tmp/demo_world/bags/route_06 --model runs/lite/weights.pt --out runs/td06
  bevpf run --log run1/ --map ortho.tif --method dead_reckoning --init 603061.1,4478917.6,-2.12 --out runs/dr
"""

# The library's `runner.METHODS` and `feature_cache.CACHE_POLICIES`, spelt out so that building the CLI
# parser imports no torch (tests/app/test_cli_run.py checks they agree).
METHODS = ("bevpf", "dead_reckoning", "retrieval", "gps")
CACHE_POLICIES = ("reuse", "per_frame")


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--log", required=True, type=Path, metavar="L",
                        help="the recording (ROS bag or dataset folder)")
    parser.add_argument("--map", type=Path, default=None, metavar="M",
                        help="orthophoto GeoTIFF (default: the map named in the log's sidecar)")
    parser.add_argument("--model", type=Path, default=None, metavar="CKPT",
                        help="network checkpoint or weights export for bevpf and retrieval (default: "
                             "models/lite_demo.pt on a synthetic world's log, else models/lite_real.pt)")
    parser.add_argument("--init", default="gt", metavar="gt|X,Y,THETA|global",
                        help="start pose: 'gt', or UTM easting,northing in metres and heading in radians "
                             "(default: %(default)s)")
    parser.add_argument("--method", choices=METHODS, default="bevpf", help="localization method (default: %(default)s)")
    parser.add_argument("--filter", default=None, metavar="CFG",
                        help="filter config: a name in configs/filter/ or a YAML file (default: the paper's "
                             "defaults with the checkpoint's own settings, e.g. its learned tau_s)")
    parser.add_argument("--recovery", action="store_true",
                        help="lost-track detection and recovery (config section 'recovery')")
    parser.add_argument("--source", default="default", metavar="CFG",
                        help="source config: a name in configs/sources/ or a YAML file (default: %(default)s)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. filter.tau_s=0.5 (repeatable)")
    add_method_config_argument(parser)
    parser.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N", help="device (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the filter's random generator (default: 0)")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch CPU threads (default: torch's choice; 1 is faster when other work holds a core)")
    parser.add_argument("--aerial-cache", choices=CACHE_POLICIES, default="reuse",
                        help="reuse aerial features while the particles stay inside the crop, or a new crop "
                             "every frame as in the paper (default: %(default)s)")
    parser.add_argument("--frames", default=None, metavar="A:B", help="frame range, Python slice (default: all)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="run folder")
    parser.add_argument("--no-plot", action="store_true", help="do not draw trajectory.png")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def parse_frame_range(text: str | None) -> tuple[int, int | None]:
    if text is None:
        return 0, None
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(start or 0), (int(stop) if stop else None)
    except ValueError:
        raise ValueError(f"--frames {text!r}: expected A:B, a slice of frame indices (e.g. 0:100 or 50:)") from None


def parse_device(text: str) -> str:
    import torch

    try:
        device = torch.device(text)
    except RuntimeError:
        raise ValueError(f"--device {text!r}: expected cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {text!r}: expected cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {text}: CUDA is not available on this machine")
    return str(device)


def default_map(log: Path) -> Path:
    from bevpf_core.data.bag_files import read_sidecar, sidecar_path

    sidecar = read_sidecar(log) if log.exists() else None
    if not sidecar or not sidecar.get("map_path"):
        raise ValueError(f"--map is required: the log {log} has no sidecar naming its map")
    path = Path(sidecar["map_path"])
    return path if path.is_absolute() else sidecar_path(log).parent / path


def resolve_filter(filter_name: str | None, model_path: Path | None = None):
    """The `FilterConfig` of `--filter NAME|FILE`, or without one the paper's defaults
    (`configs/filter/default.yaml`) with the filter settings the checkpoint carries (its learned τ_s)."""
    from app.paths import config_dir, config_file
    from bevpf_core.config import ConfigError, FilterConfig
    from bevpf_core.config.loader import load_section

    filter_path = config_file("filter", filter_name or "default")
    if not filter_path.is_file():
        known = sorted(p.stem for p in (config_dir() / "filter").glob("*.yaml"))
        raise ConfigError(f"--filter {filter_name!r}: not found ({filter_path}); known: {', '.join(known) or 'none'}")
    config = load_section(filter_path, FilterConfig)
    if filter_name is None and model_path is not None and Path(model_path).is_file():
        from bevpf_core.training.checkpoint import read_checkpoint_info

        carried = read_checkpoint_info(model_path).inference.get("filter", {})
        if carried:
            try:
                config = FilterConfig.model_validate({**config.model_dump(), **carried})
            except ValueError as exc:
                raise ConfigError(f"{model_path}: its filter settings {carried} do not validate: {exc}") from None
    return config


def resolve_config(args: argparse.Namespace):
    """The `BevpfConfig` of the command line (see the epilog)."""
    from app.paths import config_dir, config_file
    from bevpf_core.config import BevpfConfig, ConfigError, MapConfig, SourceConfig, apply_overrides
    from bevpf_core.config.loader import load_section
    from bevpf_core.localization.runner import check_model_overrides

    source_path = config_file("sources", args.source)
    if not source_path.is_file():
        known = sorted(p.stem for p in (config_dir() / "sources").glob("*.yaml"))
        raise ConfigError(f"--source {args.source!r}: not found ({source_path}); known: {', '.join(known) or 'none'}")
    config = BevpfConfig(
        filter=resolve_filter(getattr(args, "filter", None), getattr(args, "model", None)),
        map=load_section(config_file("map"), MapConfig),
        source=load_section(source_path, SourceConfig),
    )
    check_model_overrides(args.overrides)
    map_path = args.map if args.map is not None else None
    if map_path is None and not any(o.strip().startswith("map.path=") for o in args.overrides):
        map_path = default_map(args.log)
    if map_path is not None:
        if not Path(map_path).is_file():
            raise FileNotFoundError(f"--map {map_path}: no such orthophoto")
        config = config.model_copy(update={"map": config.map.model_copy(update={"path": Path(map_path)})})
    return apply_overrides(config, args.overrides)


def run(args: argparse.Namespace) -> int:
    from bevpf_core.localization.runner import RunSpec, localize, parse_init

    if not args.log.exists():
        raise FileNotFoundError(f"--log {args.log}: no such recording")
    init = parse_init(args.init)
    start, stop = parse_frame_range(args.frames)
    device = parse_device(args.device)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be ≥ 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    if args.method in ("bevpf", "retrieval") and args.model is None:
        from app.models import default_model

        args.model = default_model(log=args.log)
    if args.model is not None and not args.model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such checkpoint")
    config, applied = apply_method_settings(resolve_config(args), args.method, args.method_config, args.overrides)
    if applied:
        print(applied)
    spec = RunSpec(
        log_path=args.log,
        model_path=args.model,
        method=args.method,
        init=init,
        device=device,
        seed=args.seed,
        aerial_cache=args.aerial_cache,
        start=start,
        stop=stop,
        recovery=args.recovery,
    )
    summary = localize(spec, config, args.out, progress=not args.quiet, plot=not args.no_plot)
    print(f"{summary.rows} poses of {summary.frames} frames -> {summary.csv_path}")
    if summary.ate is not None:
        a = summary.ate
        line = f"ATE {a.rmse_m:.3f} m (position RMSE over {a.n} poses), heading RMSE {a.heading_rmse_deg:.2f} deg"
        if summary.ate_dead_reckoning is not None and args.method != "dead_reckoning":
            line += f"; dead reckoning {summary.ate_dead_reckoning.rmse_m:.3f} m"
        print(line)
    else:
        print("no ground truth in the log: no ATE")
    t = summary.timings_median_ms
    if not math.isnan(t.get("total", math.nan)):
        print("median per frame: " + ", ".join(f"{k} {v:.0f} ms" for k, v in t.items()))
    if summary.cache is not None:
        c = summary.cache
        print(f"aerial crops encoded: {c.computed} for {c.requests} updates ({100 * c.reuse_rate:.0f} % reused)")
    return 0
