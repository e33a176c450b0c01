"""`bevpf log`: inspect recordings (ROS bags, TartanDrive folders)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.paths import config_dir, config_file
from bevpf_core.config.loader import ConfigError, load_section
from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.loginfo import format_log_info, log_info

NAME = "log"
HELP = "Inspect a recording: topics, rates, duration, path lengths, paired frames."

INFO_EPILOG = """\
The source config says which topic plays which role (rgb, depth, odometry, ground truth, GPS, …)
and which kind of recording PATH is (rosbag, tartandrive_scene, tartandrive_kitti). Every pose
(Odometry, PoseStamped, PoseWithCovarianceStamped) and NavSatFix topic gets a path length whatever
its role; GPS fixes are projected to UTM first. Bags without a camera are fine (0 frames).

Examples:
  bevpf log info run1/                                   # our ROS 2 mcap recording
  bevpf log info test1.bag --source husky_robot_localization
  bevpf log info td/figure_8 --source tartandrive_scene --json
"""


def _load_source(name: str) -> SourceConfig:
    path = config_file("sources", name)
    if not path.is_file():
        known = sorted(p.stem for p in (config_dir() / "sources").glob("*.yaml"))
        raise ConfigError(f"source config {name!r} not found ({path}); known: {', '.join(known) or 'none'}")
    return load_section(path, SourceConfig)


def run_info(args: argparse.Namespace) -> int:
    source = _load_source(args.source)
    info = log_info(args.path, source)
    if args.json:
        print(json.dumps(info.to_dict(), indent=2))
    else:
        print(format_log_info(info))
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser(
        "info",
        help="summarise a recording",
        description="Summarise a recording: topics (type, count, rate), duration, path lengths, paired frames.",
        epilog=INFO_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    info.add_argument("path", metavar="PATH", type=Path, help="bag file or directory, or dataset folder")
    info.add_argument(
        "--source",
        metavar="CFG",
        default="default",
        help="source config: a name in configs/sources/ or a YAML file (default: %(default)s)",
    )
    info.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    info.set_defaults(func=run_info)
