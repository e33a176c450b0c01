"""`bevpf world`: generate synthetic off-road worlds and benchmark their ground renderer."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

NAME = "world"
HELP = "Generate a synthetic off-road world (orthophoto, route bags, manifest) or benchmark its renderer."

GENERATE_EPILOG = """\
Writes OUT/aerial.tif (UTM orthophoto), OUT/bags/route_NN (ROS 2 mcap bags with RGB-D, wheel
odometry, ground truth and GPS), OUT/manifest.yaml (parameters, routes, splits) and
OUT/contact_sheet.png. The output depends only on the preset and the seed.

Presets: demo (1 km², 8 routes of 0.5-0.9 km at 3 Hz, a few minutes on 2 cores),
small (300 m, 4 short routes, 96x72 images, seconds), canopy (500 m under dense forest).

Examples:
  bevpf world generate --preset demo --seed 0 --out /tmp/demo_world
  bevpf world generate --preset small --seed 3 --out worlds/small --workers 1
"""


def run_generate(args: argparse.Namespace) -> int:
    from bevpf_core.data.world.generate import generate_world

    start = time.perf_counter()
    manifest = generate_world(
        args.preset, args.seed, args.out, workers=args.workers, progress=not args.quiet, overwrite=args.overwrite
    )
    elapsed = time.perf_counter() - start
    frames = sum(r.frames for r in manifest.routes)
    length = sum(r.length_m for r in manifest.routes)
    print(f"world '{manifest.name}' (seed {manifest.seed}) written to {args.out} in {elapsed:.1f} s")
    print(f"  map: {manifest.map.path} {manifest.map.width_px}×{manifest.map.height_px} px, EPSG:{manifest.epsg}")
    print(f"  canopy over trails: {100 * manifest.canopy_trail_frac:.1f} %")
    for r in manifest.routes:
        print(
            f"  {r.name} {r.split:<11} {r.length_m:7.1f} m {r.frames:5d} frames {r.mean_speed_mps:4.2f} m/s "
            f"dead-reckoning drift {100 * r.dead_reckoning_drift_frac:5.1f} %"
        )
    print(f"  total: {length / 1000:.2f} km, {frames} frames")
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from bevpf_core.data.world.bench import benchmark_render

    print(benchmark_render(args.preset, args.seed, args.size, args.frames))
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    from bevpf_core.data.world.presets import PRESETS

    sub = parser.add_subparsers(dest="world_command", metavar="SUBCOMMAND", required=True)
    gen = sub.add_parser(
        "generate",
        help="generate a world",
        description="Generate a synthetic off-road world: orthophoto, one bag per route, manifest, contact sheet.",
        epilog=GENERATE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    gen.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="world parameters (default: demo)")
    gen.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    gen.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    gen.add_argument("--workers", type=int, default=2, help="rendering processes (default: 2)")
    gen.add_argument("--overwrite", action="store_true", help="replace a world already in DIR")
    gen.add_argument("--quiet", action="store_true", help="no progress bars")
    gen.set_defaults(func=run_generate)

    bench = sub.add_parser(
        "bench",
        help="time the ground renderer",
        description="Render square RGB-D frames along a route of a preset world in one process on one "
        "thread and print frames per second (the world's generation is timed separately).",
    )
    bench.add_argument("--size", type=int, default=256, help="frame side in pixels (default: 256)")
    bench.add_argument("--frames", type=int, default=30, help="frames to time (default: 30)")
    bench.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="world (default: demo)")
    bench.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    bench.set_defaults(func=run_bench)
