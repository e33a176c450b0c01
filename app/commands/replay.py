"""`bevpf replay`: stream a recorded log to a console's live ingest as if it were a robot."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

NAME = "replay"
HELP = "Replay a recorded log as a live robot: stream it to a console's /api/ingest websocket at real time."

EPILOG = """\
Sends the log's camera info, RGB (JPEG), depth (16-bit PNG, mm), odometry and GPS at the log's own
rate times --rate (the bag's odometry and GPS topics at their own rates where they are denser than
the camera). --rate inf sends as fast as the link allows. Prints what was sent and the console's
counters: frames assembled, frames dropped (latest wins) and messages refused by reason.

The token (if the console has one) is --token, else the environment variable BEVPF_TOKEN.

Examples:
  bevpf replay --log /tmp/demo_world/bags/route_06 --url ws://localhost:8080/api/ingest
  bevpf replay --log run1/ --url ws://robot-console:8080/api/ingest --rate 2 --frames 100:400
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--log", required=True, type=Path, metavar="L",
                        help="the recording (ROS bag or dataset folder)")
    parser.add_argument("--url", required=True, metavar="URL", help="the console's ingest websocket, ws://HOST:PORT/api/ingest")
    parser.add_argument("--rate", type=float, default=1.0, metavar="R",
                        help="speed factor over real time; inf: as fast as possible (default: %(default)s)")
    parser.add_argument("--token", default=None, metavar="T", help="operator token (default: $BEVPF_TOKEN)")
    parser.add_argument("--source", default="default", metavar="CFG",
                        help="source config: a name in configs/sources/ or a YAML file (default: %(default)s)")
    parser.add_argument("--frames", default=None, metavar="A:B", help="frame range, Python slice (default: all)")
    parser.add_argument("--jpeg-quality", type=int, default=90, metavar="Q", help="JPEG quality (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.commands.run import parse_frame_range
    from app.paths import config_dir, config_file
    from bevpf_core.config import ConfigError, SourceConfig
    from bevpf_core.config.loader import load_section
    from bevpf_core.data.loginfo import open_log
    from bevpf_core.live.client import IngestClient, ReplayStreams, read_bag_streams, replay_log

    if not args.log.exists():
        raise FileNotFoundError(f"--log {args.log}: no such recording")
    if not args.rate > 0 or math.isnan(args.rate):
        raise ValueError(f"--rate {args.rate}: must be > 0 (inf: as fast as possible)")
    if not 1 <= args.jpeg_quality <= 100:
        raise ValueError(f"--jpeg-quality {args.jpeg_quality}: must be in 1–100")
    start, stop = parse_frame_range(args.frames)
    source_path = config_file("sources", args.source)
    if not source_path.is_file():
        known = sorted(p.stem for p in (config_dir() / "sources").glob("*.yaml"))
        raise ConfigError(f"--source {args.source!r}: not found ({source_path}); known: {', '.join(known) or 'none'}")
    source = load_section(source_path, SourceConfig)
    log = open_log(args.log, source)
    streams = read_bag_streams(args.log, source) if source.kind == "rosbag" else ReplayStreams()
    token = args.token or os.environ.get("BEVPF_TOKEN") or None
    try:
        with IngestClient(args.url, token) as client:
            report = replay_log(log, client, rate=args.rate, progress=not args.quiet, streams=streams,
                                start=start, stop=stop, jpeg_quality=args.jpeg_quality)
    finally:
        if hasattr(log, "close"):
            log.close()
    lag = "" if math.isnan(report.max_lag_s) else f"max lag {report.max_lag_s:.3f} s, "
    print(
        f"sent {report.frames} frames, {report.odometry_messages} odometry, {report.gps_messages} GPS "
        f"({report.messages} messages, {report.bytes_sent / 1e6:.1f} MB) over {report.wall_s:.1f} s: "
        f"{report.rate_achieved:.2f}× real time ({lag}{report.encode_ms_median:.1f} ms to encode a frame)"
    )
    if report.status is not None:
        status = report.status
        refused = ", ".join(f"{k} {v}" for k, v in sorted(status.rejected.items())) or "none"
        print(f"console: {status.received} messages received, refused: {refused}")
        if status.assembler is not None:
            a = status.assembler
            print(f"console: {a['frames_emitted']} frames assembled, {a['frames_dropped']} dropped (latest wins), "
                  f"{a['pending']} messages pending")
    return 0
