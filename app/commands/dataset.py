"""`bevpf dataset`: write a dataset manifest (`init`) and check one (`check`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.paths import config_dir

NAME = "dataset"
HELP = "Write a dataset manifest (dataset.yaml) from a map and recordings, or check one."

INIT_EPILOG = """\
Every recording drives on the one map and is read with the one source config (edit the manifest
for more maps or per-recording configs; docs/datasets.md). Recordings come per split, or from a
folder: each ROS bag in it (.bag, .mcap, .db3 file or ROS 2 bag folder; for a TartanDrive source,
each scene folder) becomes a recording, in the split its bag's sidecar names, else --default-split.

Examples:
  bevpf dataset init --map farm/ortho.tif --source default --out farm/dataset.yaml \\
      --train farm/bags/run1 farm/bags/run2 --unseen-test farm/bags/run3
  bevpf dataset init --map ortho.tif --source husky.yaml --out farm/dataset.yaml --folder farm/bags
  bevpf dataset init --map td/gascola.tif --source tartandrive_scene --out td/dataset.yaml \\
      --folder td/scenes --default-split unseen_test --split holdout=td/extra/figure_8
"""

CHECK_EPILOG = """\
Opens every recording with its source config and reports, per recording: frames paired and used
(frame / time range), ground-truth coverage, share of ground-truth poses on the map, intrinsics,
image size, valid depth on sampled frames, time span and path length; then every problem (what
makes a recording unusable) and warning. Writes OUT/check.json, OUT/tracks.png (every ground-truth
track on its map, coloured by split) and OUT/contact_sheet.png (sample RGB and depth frames).
Exit status: 0 when every recording is usable, 1 when any is not, 2 on bad arguments.

Examples:
  bevpf dataset check farm/dataset.yaml
  bevpf dataset check worlds/demo --json --samples 5 --out /tmp/demo_check
"""


def _parse_split(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name.strip() or not path.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=PATH (e.g. holdout=bags/run4), got {text!r}")
    return name.strip(), path.strip()


def _splits(args: argparse.Namespace) -> dict[str, list[Path]]:
    splits: dict[str, list[Path]] = {}
    for split, paths in (("train", args.train), ("seen_test", args.seen_test), ("unseen_test", args.unseen_test)):
        if paths:
            splits.setdefault(split, []).extend(paths)
    for name, path in args.split or []:
        splits.setdefault(name, []).append(Path(path))
    return splits


def run_init(args: argparse.Namespace) -> int:
    from bevpf_core.data.dataset import manifest_file
    from bevpf_core.data.dataset_init import init_dataset

    out = manifest_file(args.out)
    spec = init_dataset(
        out,
        map_path=args.map,
        source=args.source,
        sources_dir=config_dir() / "sources",
        splits=_splits(args),
        folder=args.folder,
        default_split=args.default_split,
        map_key=args.map_key,
        name=args.name,
        force=args.force,
    )
    counts: dict[str, int] = {}
    for rec in spec.recordings:
        counts[rec.split] = counts.get(rec.split, 0) + 1
    listing = ", ".join(f"{n} {split}" for split, n in counts.items())
    n = len(spec.recordings)
    print(f"dataset '{spec.name}' written to {out}: {n} recording{'s' if n != 1 else ''} ({listing}), "
          f"map '{next(iter(spec.maps))}'")
    for rec in spec.recordings:
        print(f"  {rec.name:<24} {rec.split:<12} {rec.path}")
    print(f"next: bevpf dataset check {out}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from bevpf_core.data.dataset_check import check_dataset, load_dataset_for_check
    from bevpf_core.data.dataset_plots import draw_contact_sheet, draw_tracks
    from bevpf_core.data.dataset_report import format_report, report_to_dict

    if args.samples < 1:
        raise ValueError(f"--samples must be at least 1, got {args.samples}")
    dataset, static = load_dataset_for_check(args.dataset)
    splits = [s.strip() for s in args.splits.split(",") if s.strip()] if args.splits else None
    progress = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        def progress(items):
            return tqdm(items, desc="checking recordings", unit="recording", leave=False)

    report = check_dataset(
        dataset, config_dir() / "sources", sample_frames=args.samples, splits=splits, static_problems=static,
        progress=progress,
    )
    out = args.out or dataset.root / "check"
    out.mkdir(parents=True, exist_ok=True)
    data = report_to_dict(report)
    (out / "check.json").write_text(json.dumps(data, indent=2) + "\n")
    tracks = draw_tracks(report, out / "tracks.png")
    sheet = draw_contact_sheet(report, out / "contact_sheet.png")
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(format_report(report))
    where = sys.stderr if args.json else sys.stdout
    print(f"report: {out / 'check.json'}\ntracks: {tracks}\nsample frames: {sheet}", file=where)
    return 0 if report.usable else 1


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND", required=True)
    init = sub.add_parser(
        "init",
        help="write a dataset.yaml from a map, a source config and recordings",
        description="Write a dataset manifest (dataset.yaml) from one map, one source config and recordings.",
        epilog=INIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    init.add_argument("--map", metavar="M", type=Path, required=True, help="the orthophoto (GeoTIFF in any CRS)")
    init.add_argument(
        "--source",
        metavar="CFG",
        default="default",
        help="source config of the recordings: a name in configs/sources/ or a YAML file (default: %(default)s)",
    )
    init.add_argument("--out", metavar="DIR/dataset.yaml", type=Path, required=True,
                      help="the manifest to write (a folder means FOLDER/dataset.yaml)")
    init.add_argument("--name", metavar="N", help="dataset name (default: the manifest folder's name)")
    init.add_argument("--map-key", metavar="KEY", help="the map's key in the manifest (default: from its file name)")
    for flag, split in (("--train", "train"), ("--seen-test", "seen_test"), ("--unseen-test", "unseen_test")):
        init.add_argument(flag, metavar="P", type=Path, nargs="+", action="extend",
                          help=f"recordings of split {split!r} (bag files or folders)")
    init.add_argument("--split", metavar="NAME=P", type=_parse_split, nargs="+", action="extend",
                      help="recordings of any split, one NAME=PATH each (repeatable)")
    init.add_argument("--folder", metavar="DIR", type=Path, help="add every recording found in this folder")
    init.add_argument("--default-split", metavar="S", default="train",
                      help="split of --folder recordings whose sidecar names none (default: %(default)s)")
    init.add_argument("--force", action="store_true", help="overwrite an existing manifest")
    init.set_defaults(func=run_init)

    check = sub.add_parser(
        "check",
        help="open every recording of a dataset and report what it holds and what is wrong",
        description="Check a dataset manifest: open every recording with its source config and report on it.",
        epilog=CHECK_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument("dataset", metavar="DATASET", type=Path, help="dataset.yaml (or the folder holding it)")
    check.add_argument("--out", metavar="DIR", type=Path,
                       help="where check.json and the PNGs go (default: check/ beside the manifest)")
    check.add_argument("--json", action="store_true", help="print the report as JSON instead of text")
    check.add_argument("--samples", metavar="K", type=int, default=3,
                       help="sample frames decoded per recording (default: %(default)s)")
    check.add_argument("--splits", metavar="S,S", help="check only these splits (comma-separated)")
    check.set_defaults(func=run_check)
