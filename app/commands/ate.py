"""`bevpf ate`: absolute trajectory error of an estimate against ground truth."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from bevpf_core.evaluation.metrics import STATISTICS, AteResult, ate
from bevpf_core.evaluation.trajectory import DEFAULT_MAX_DT_S, TRAJECTORY_FORMATS, read_trajectory

NAME = "ate"
HELP = "Absolute trajectory error of an estimate against ground truth (UTM, no alignment)."

EPILOG = f"""\
Formats:
  csv   our CSV: a header row with columns t, x, y, theta (s, UTM m, rad) and any extras
  tum   TUM: 't x y z qx qy qz qw' per line (heading = yaw of the quaternion, '#' comments allowed)
  auto  by extension (.csv, .tum), else by the first data line

Ground truth is interpolated linearly at the estimate's timestamps (shortest arc for the heading).
Estimate poses outside the ground truth's time span, or inside a ground-truth gap longer than
--max-dt (default {DEFAULT_MAX_DT_S:g} s), are dropped and counted. Position error is 2-D (easting,
northing); heading error is |wrap(theta_est - theta_gt)|.

Example:
  bevpf ate runs/td01/trajectory.csv data/td01/gt.tum --json
"""


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not value > 0.0 or math.isnan(value):
        raise argparse.ArgumentTypeError(f"must be > 0 seconds, got {text}")
    return value


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("est", metavar="EST", type=Path, help="estimated trajectory file")
    parser.add_argument("gt", metavar="GT", type=Path, help="ground-truth trajectory file (same UTM zone and clock)")
    parser.add_argument("--est-format", choices=TRAJECTORY_FORMATS, default="auto",
                        help="format of EST (default: %(default)s)")
    parser.add_argument("--gt-format", choices=TRAJECTORY_FORMATS, default="auto",
                        help="format of GT (default: %(default)s)")
    parser.add_argument("--max-dt", metavar="S", type=_positive_seconds, default=DEFAULT_MAX_DT_S,
                        help="longest ground-truth gap to interpolate across, seconds (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    parser.set_defaults(func=run)


def format_table(result: AteResult, est: Path, gt: Path) -> str:
    """The metrics as a small aligned text table with units in the headers."""
    rows = [("", "position [m]", "heading [deg]")]
    rows += [(k, f"{getattr(result, f'{k}_m'):.3f}", f"{getattr(result, f'heading_{k}_deg'):.3f}")
             for k in STATISTICS]
    widths = [max(len(row[j]) for row in rows) for j in range(3)]
    lines = [
        f"estimate:     {est}",
        f"ground truth: {gt}",
        f"poses:        {result.n} associated, {result.n_dropped} dropped "
        f"({result.n_dropped_outside} outside the ground truth's span, "
        f"{result.n_dropped_gap} in gaps > {result.max_dt_s:g} s)",
        "",
    ]
    for row in rows:
        lines.append(f"{row[0]:<{widths[0]}}  {row[1]:>{widths[1]}}  {row[2]:>{widths[2]}}".rstrip())
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    est = read_trajectory(args.est, args.est_format)
    gt = read_trajectory(args.gt, args.gt_format)
    result = ate(est, gt, max_dt_s=args.max_dt)
    if args.json:
        print(json.dumps({"est": str(args.est), "gt": str(args.gt), **result.to_dict()}, indent=2))
    else:
        print(format_table(result, args.est, args.gt))
    return 0
