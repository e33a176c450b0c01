"""`bevpf eval`: every method on every recording of a dataset, with seeds; tables and figures
(`bevpf_core.localization.evaluate`, `bevpf_core.localization.eval_report`)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from app.commands.method_settings import METHOD_CONFIG, add_method_config_argument, load_method_settings
from app.commands.run import CACHE_POLICIES, METHODS

NAME = "eval"
HELP = "Evaluate the methods on every recording of a dataset: per-route and per-split tables, targets, figures."

EPILOG = """\
Runs each method on each recording ("route") of the selected splits of a dataset (dataset.yaml, see
docs/datasets.md; written by `bevpf dataset init`, `bevpf world generate` or `bevpf world drape`), each
on its own map with its own source config and frame range, from the ground-truth start pose, into
OUT/runs/<route>/<method>/seed<k>/
(the run folder of `bevpf run`). bevpf and retrieval run once per seed (0 … K−1); dead_reckoning and
gps are deterministic and run once. A run that finished with the same spec, config and checkpoint is
skipped, so an interrupted evaluation resumes where it stopped.

Config: the checkpoint's filter settings (its learned tau_s) over configs/filter/default.yaml, or
configs/filter/<--filter>.yaml when given; configs/map/default.yaml with each recording's map and its
source config from the dataset; then --set overrides (as `bevpf run`). Then each method's own
settings, for its runs only: configs/methods/default.yaml (or --method-config), e.g. the retrieval
filter's own tau_s (its cosine scores are on another scale than the network's learned scores), then
--method-set METHOD:KEY=VALUE (filter.*, global_init.*, recovery.* and the model's inference keys).

Writes to OUT: results.csv (one row per run with every metric), table_routes.md/.csv (per route and
method: ATE RMSE, median, max, heading RMSE, mean ± std over seeds), table_splits.md/.csv (per split,
with the ratios to dead reckoning and retrieval, and the targets: unseen-test ATE ≤ --target-ate,
ATE ≥ 5× below dead reckoning and ≥ 3× below retrieval on every split, no error over 10 m),
summary.json, cdf.png (error CDF per method and split) and trajectories_<split>.png (the routes on
their orthophoto; one figure per map when the dataset has several). Prints table_splits.md.

Across processes and machines (docs/evaluation.md): --workers K runs the runs on K processes of one
torch thread each. --shard I/N (I = 1 … N) runs only shard I's part of the runs into OUT/runs/ and
leaves OUT/shards/shard-I-of-N.json instead of the tables; once every shard has finished,
`bevpf eval --merge OUT` (the shards shared OUT) or `bevpf eval --merge OUT --from DIR1 DIR2 …` (each
shard had its own folder) checks that every run is there exactly once and writes the tables and
figures. The numbers are those of one process on one thread (--threads 1), whatever K or N.

Examples:
  bevpf eval --manifest /tmp/demo_world/dataset.yaml --model models/lite_demo.pt --seeds 3 --threads 1 \\
      --out runs/eval_demo
  bevpf eval --manifest my_farm/dataset.yaml --model runs/my_farm/weights.pt --splits unseen_test --out runs/farm
  bevpf eval --manifest world/dataset.yaml --methods dead_reckoning,gps --splits unseen_test --out runs/dr
  bevpf eval --manifest world/dataset.yaml --method-set retrieval:filter.tau_s=0.3 --splits train --out runs/tau
  bevpf eval --manifest world/dataset.yaml --seeds 3 --workers 8 --out runs/eval
  bevpf eval --manifest world/dataset.yaml --seeds 3 --shard ${SLURM_ARRAY_TASK_ID}/8 --out /shared/eval
  bevpf eval --merge /shared/eval
"""

DEFAULT_METHODS = ("bevpf", "retrieval", "dead_reckoning", "gps")


def _names(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    add = parser.add_argument
    evaluation = [  # what an evaluation is and how it runs; a merge takes all of it from the shards
        add("--manifest", type=Path, default=None, metavar="DATASET",
            help="the dataset.yaml (or its folder); required unless --merge"),
        add("--model", type=Path, default=None, metavar="CKPT",
            help="network checkpoint for bevpf and retrieval (default: models/lite_demo.pt on a "
                 "synthetic world, else models/lite_real.pt)"),
        add("--out", type=Path, default=None, metavar="DIR", help="evaluation folder; required unless --merge"),
        add("--seeds", type=int, default=1, metavar="K", help="seeds per particle-filter method (default: %(default)s)"),
        add("--methods", type=_names, default=DEFAULT_METHODS, metavar="M1,M2,...",
            help=f"methods, in report order (default: {','.join(DEFAULT_METHODS)}; known: {', '.join(METHODS)})"),
        add("--splits", type=_names, default=None, metavar="S1,S2,...",
            help="splits to evaluate (default: every split of the dataset)"),
        add("--routes", type=_names, default=None, metavar="R1,R2,...",
            help="only these recordings (default: every recording of the splits)"),
        add("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
            help="override a config value, e.g. filter.tau_s=0.05 (repeatable)"),
        add("--filter", default=None, metavar="CFG",
            help="filter config: a name in configs/filter/ or a YAML file (default: the paper's "
                 "defaults with the checkpoint's own settings)"),
        add_method_config_argument(parser),
        add("--method-set", dest="method_sets", action="append", default=[], metavar="METHOD:KEY=VALUE",
            help="one method's own setting over --method-config's, e.g. retrieval:filter.tau_s=0.3 (repeatable)"),
        add("--threads", type=int, default=None, metavar="N",
            help="torch CPU threads of a one-process run (default: torch's choice; each of --workers K uses one)"),
        add("--device", default="cpu", metavar="cpu|cuda|cuda:N", help="device (default: %(default)s)"),
        add("--frames", default=None, metavar="A:B", help="frame range of every route, Python slice (default: all)"),
        add("--aerial-cache", choices=CACHE_POLICIES, default="reuse",
            help="aerial feature reuse, as `bevpf run` (default: %(default)s)"),
        add("--recovery", action="store_true",
            help="bevpf with lost-track detection and recovery, as `bevpf run --recovery`"),
        add("--target-ate", type=float, default=2.0, metavar="M",
            help="the unseen-test ATE target in metres (default: %(default)s; 3 for the canopy world)"),
        add("--workers", type=int, default=1, metavar="K",
            help="run the runs on K processes of one torch thread each (default: %(default)s: in this one)"),
        add("--shard", default=None, metavar="I/N",
            help="run only shard I (1 … N) of N of the runs, into OUT/runs/, for a later --merge"),
    ]
    add("--merge", type=Path, default=None, metavar="OUT",
        help="write the tables and figures of a sharded evaluation into OUT, from its shards' runs")
    add("--from", dest="sources", type=Path, nargs="+", action="extend", default=[], metavar="DIR",
        help="with --merge: the shards' evaluation folders (default: OUT, the shards shared it)")
    add("--no-plot", action="store_true", help="no figures (neither per run nor of the evaluation)")
    add("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run, evaluation_options=tuple((a.option_strings[0], a.dest, a.default) for a in evaluation))


def _command_line(args: argparse.Namespace) -> str:
    """The evaluation's command line, spelt out (for the report)."""
    parts = ["bevpf", "eval", "--manifest", str(args.manifest)]
    if args.model is not None:
        parts += ["--model", str(args.model)]
    for item in args.overrides:
        parts += ["--set", item]
    if args.filter is not None:
        parts += ["--filter", args.filter]
    if args.method_config != METHOD_CONFIG:
        parts += ["--method-config", args.method_config]
    for item in args.method_sets:
        parts += ["--method-set", item]
    parts += ["--seeds", str(args.seeds), "--methods", ",".join(args.methods)]
    if args.splits is not None:
        parts += ["--splits", ",".join(args.splits)]
    if args.routes is not None:
        parts += ["--routes", ",".join(args.routes)]
    if args.frames is not None:
        parts += ["--frames", args.frames]
    if args.aerial_cache != "reuse":
        parts += ["--aerial-cache", args.aerial_cache]
    if args.recovery:
        parts.append("--recovery")
    if args.target_ate != 2.0:
        parts += ["--target-ate", f"{args.target_ate:g}"]
    parts += ["--device", args.device, "--out", str(args.out)]
    if args.threads is not None:
        parts += ["--threads", str(args.threads)]
    if args.workers != 1:
        parts += ["--workers", str(args.workers)]
    return shlex.join(parts)


def resolve_eval_config(args: argparse.Namespace, map_path: Path):
    """The `BevpfConfig` of every run: `bevpf run`'s resolution (`run.resolve_config`) with a map (the
    evaluation sets each recording's own map and source config)."""
    from app.commands.run import resolve_config

    return resolve_config(
        argparse.Namespace(log=None, map=map_path, source="default", filter=args.filter, overrides=args.overrides,
                           model=args.model)
    )


def reject_source_overrides(overrides: list[str]) -> None:
    """A dataset gives every recording its source config: `--set source.*` would be silently lost."""
    from bevpf_core.config import ConfigError

    for item in overrides:
        if item.strip().startswith("source."):
            raise ConfigError(
                f"--set {item!r}: with a dataset each recording is read with its own source config; "
                "set it in the dataset's 'source' field of the recording"
            )


def resolve_method_overrides(args: argparse.Namespace) -> dict[str, tuple[str, ...]]:
    """Each evaluated method's own settings: --method-config's file (its methods that are evaluated),
    then --method-set items, which replace the file's value of the same key.

    Raises:
        ConfigError: no such file, a file that does not validate (`MethodSettings`), an item not
            METHOD:KEY=VALUE or of a method that is not evaluated, or a setting the config refuses.
    """
    from bevpf_core.config import ConfigError
    from bevpf_core.localization.evaluate import check_method_overrides

    _, in_file = load_method_settings(args.method_config)
    settings = {method: {item.partition("=")[0].strip(): item for item in items}
                for method, items in in_file.items() if method in args.methods}
    for given in args.method_sets:
        method, sep, item = given.partition(":")
        method = method.strip()
        if not sep or "=" not in item:
            raise ConfigError(f"--method-set {given!r}: expected METHOD:KEY=VALUE, e.g. retrieval:filter.tau_s=0.3")
        if method not in args.methods:
            raise ConfigError(f"--method-set {given!r}: {method!r} is not one of the methods evaluated "
                              f"(--methods {','.join(args.methods)})")
        check_method_overrides(method, [item])
        settings.setdefault(method, {})[item.partition("=")[0].strip()] = item.strip()
    return {method: tuple(items.values()) for method, items in settings.items()}


def run(args: argparse.Namespace) -> int:
    from app.commands.run import parse_device, parse_frame_range
    from app.paths import config_dir
    from bevpf_core.data.dataset import load_dataset
    from bevpf_core.localization.eval_report import write_report
    from bevpf_core.localization.eval_shards import Shard
    from bevpf_core.localization.eval_statistics import Targets
    from bevpf_core.localization.evaluate import EvalSpec, run_evaluation

    if args.merge is not None:
        return merge(args)
    if args.sources:
        raise ValueError("--from names the shards' folders of --merge OUT: give --merge too")
    missing = [flag for flag, value in (("--manifest", args.manifest), ("--out", args.out)) if value is None]
    if missing:
        raise ValueError(f"{' and '.join(missing)} required (or --merge OUT to merge a sharded evaluation)")
    shard = None if args.shard is None else Shard.parse(args.shard)
    if args.workers < 1:
        raise ValueError(f"--workers must be ≥ 1, got {args.workers}")
    if args.workers > 1 and args.threads not in (None, 1):
        raise ValueError(f"--threads {args.threads} with --workers {args.workers}: each worker runs on one "
                         "torch thread; drop --threads")
    if not args.manifest.exists():
        raise FileNotFoundError(f"--manifest {args.manifest}: no such file")
    dataset = load_dataset(args.manifest)
    reject_source_overrides(args.overrides)
    if args.model is None and any(m in ("bevpf", "retrieval") for m in args.methods):
        from app.models import default_model

        args.model = default_model(dataset=args.manifest)
    start, stop = parse_frame_range(args.frames)
    if args.model is not None and not args.model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such checkpoint")
    if not args.target_ate > 0:
        raise ValueError(f"--target-ate must be positive, got {args.target_ate}")
    spec = EvalSpec(
        manifest_path=args.manifest.resolve(),
        model_path=None if args.model is None else args.model.resolve(),
        methods=args.methods,
        splits=args.splits,
        routes=args.routes,
        seeds=args.seeds,
        device=parse_device(args.device),
        aerial_cache=args.aerial_cache,
        start=start,
        stop=stop,
        recovery=args.recovery,
        sources_dir=config_dir() / "sources",
        method_overrides=resolve_method_overrides(args),
    )
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be ≥ 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    config = resolve_eval_config(args, dataset.map_path(dataset.recordings[0].map))
    result = run_evaluation(spec, config, args.out, targets=Targets(unseen_ate_m=args.target_ate),
                            progress=not args.quiet, plot_runs=not args.no_plot, workers=args.workers, shard=shard)
    c = result.run_count
    runs = f"{c['planned']} runs ({c['ran']} run, {c['skipped']} already finished) in {result.wall_s:.0f} s"
    if shard is not None:
        print(f"shard {shard}: {runs} -> {args.out} (runs/, shards/{shard.marker_name})\n"
              f"when all {shard.count} shards have finished: bevpf eval --merge {shlex.quote(str(args.out))} "
              "(shards with --out folders of their own: bevpf eval --merge OUT --from DIR ...)")
        return 0
    written = write_report(result, command=_command_line(args), plots=not args.no_plot)
    print(written["table_splits.md"].read_text(), end="")
    print(f"\n{runs} -> {args.out} ({', '.join(sorted(written))})")
    return 0


def merge(args: argparse.Namespace) -> int:
    """`bevpf eval --merge OUT [--from DIR ...]`: the tables and figures of a sharded evaluation."""
    from app.paths import config_dir
    from bevpf_core.localization.eval_report import write_report
    from bevpf_core.localization.evaluate import merge_evaluation

    given = [flag for flag, dest, default in args.evaluation_options if getattr(args, dest) != default]
    if given:
        raise ValueError(f"--merge {args.merge}: {', '.join(given)} do not apply: a merge takes the evaluation "
                         "from its shards' markers (shards/shard-I-of-N.json)")
    result = merge_evaluation(args.merge, args.sources, sources_dir=config_dir() / "sources")
    command = shlex.join(["bevpf", "eval", "--merge", str(args.merge),
                          *(["--from", *map(str, args.sources)] if args.sources else [])])
    written = write_report(result, command=command, plots=not args.no_plot)
    print(written["table_splits.md"].read_text(), end="")
    c = result.run_count
    print(f"\n{c['planned']} runs merged ({c['ran']} run, {c['skipped']} already finished by the shards) "
          f"in {result.wall_s:.0f} s -> {args.merge} ({', '.join(sorted(written))})")
    return 0
