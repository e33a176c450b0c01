"""`bevpf world`: generate synthetic off-road worlds, drape real aerial photos into datasets, and
benchmark the synthetic ground renderer."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

NAME = "world"
HELP = "Generate a synthetic off-road world, drape a real aerial photo into a dataset, or benchmark the renderer."

GENERATE_EPILOG = """\
Writes OUT/aerial.tif (UTM orthophoto), OUT/bags/route_NN (ROS 2 mcap bags with RGB-D, wheel
odometry, ground truth and GPS), OUT/dataset.yaml (the dataset: the map and the routes with their
splits, for train / eval / robustness / console), OUT/world.yaml (the generator's record: parameters,
per-route statistics) and OUT/contact_sheet.png. The output depends only on the preset and the seed.

Presets: demo (1 km², 8 routes of 0.5-0.9 km at 3 Hz, a few minutes on 2 cores),
small (300 m, 4 short routes, 96x72 images, seconds), canopy (500 m under dense forest).

Examples:
  bevpf world generate --preset demo --seed 0 --out /tmp/demo_world
  bevpf world generate --preset small --seed 3 --out worlds/small --workers 1
"""


DRAPE_EPILOG = """\
Renders RGB-D ground drives from a real aerial photo draped on the terrain, with vegetation and
objects raised to heights (from --height when given, otherwise estimated from the photo: darkness,
texture, greenness), routes over open ground, drifting odometry, GPS and ground truth. Writes
DIR/dataset.yaml (the dataset manifest), DIR/world.yaml (provenance), DIR/map.tif (UTM GeoTIFF),
DIR/bags/route_NN (ROS 2 mcap) and DIR/contact_sheet.png. Same inputs and seed: same output.

Inputs: a GeoTIFF in any CRS; an image with a world file but no CRS (--crs); a plain image
(--res and --anchor: where its centre, or a given pixel, lies).

Examples:
  bevpf world drape --map ortho.tif --out datasets/farm
  bevpf world drape --map farm.tif --height chm.tif --out datasets/farm --routes 8 --seed 1
  bevpf world drape --map farm.tif --height heightmap.tif --height-kind terrain --height-scale 0.25 --out d
  bevpf world drape --map farm.png --crs EPSG:4326 --out datasets/farm     # farm.pgw in degrees
  bevpf world drape --map naip.jpg --res 0.6 --anchor 35.7184,-120.7685 --out datasets/naip
"""


def run_generate(args: argparse.Namespace) -> int:
    from bevpf_core.data.world.generate import generate_world

    start = time.perf_counter()
    record = generate_world(
        args.preset, args.seed, args.out, workers=args.workers, progress=not args.quiet, overwrite=args.overwrite
    )
    elapsed = time.perf_counter() - start
    frames = sum(r.frames for r in record.routes)
    length = sum(r.length_m for r in record.routes)
    print(f"world '{record.name}' (seed {record.seed}) written to {args.out} in {elapsed:.1f} s")
    print(f"  dataset: {Path(args.out) / 'dataset.yaml'} (bevpf train --data / bevpf eval --manifest)")
    print(f"  map: {record.map.path} {record.map.width_px}×{record.map.height_px} px, EPSG:{record.epsg}")
    print(f"  canopy over trails: {100 * record.canopy_trail_frac:.1f} %")
    for r in record.routes:
        print(
            f"  {r.name} {r.split:<11} {r.length_m:7.1f} m {r.frames:5d} frames {r.mean_speed_mps:4.2f} m/s "
            f"dead-reckoning drift {100 * r.dead_reckoning_drift_frac:5.1f} %"
        )
    print(f"  total: {length / 1000:.2f} km, {frames} frames")
    return 0


def run_drape(args: argparse.Namespace) -> int:
    from bevpf_core.data.drape import drape_world

    start = time.perf_counter()
    result = drape_world(
        args.map,
        args.out,
        height_path=args.height,
        height_kind=args.height_kind,
        height_scale=args.height_scale,
        crs=args.crs,
        res_m=args.res,
        anchor=args.anchor,
        map_res_m=args.map_res,
        routes=args.routes,
        route_length_m=args.route_length_m,
        margin_m=args.margin_m,
        seed=args.seed,
        workers=args.workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
    )
    elapsed = time.perf_counter() - start
    h, w = result.geomap.shape
    frames = sum(s.frames for s in result.stats)
    print(f"draped dataset '{result.dataset.name}' (seed {args.seed}) written to {args.out} in {elapsed:.1f} s")
    print(f"  dataset: {Path(args.out) / 'dataset.yaml'} (bevpf train --data / bevpf eval --manifest)")
    print(
        f"  map: map.tif {w}×{h} px at {result.geomap.res_m_per_px:.3f} m/px, EPSG:{result.geomap.epsg}; "
        f"raised objects ({result.heights.source}) on {100 * float((result.heights.object_m > 0.3).mean()):.1f} % "
        f"of it; routes keep {result.margin_m:.0f} m from the edge"
    )
    for s in result.stats:
        print(
            f"  {s.name} {s.split:<11} {s.length_m:7.1f} m {s.frames:5d} frames {s.mean_speed_mps:4.2f} m/s "
            f"dead-reckoning drift {100 * s.dead_reckoning_drift_frac:5.1f} %"
        )
    print(f"  total: {sum(s.length_m for s in result.stats) / 1000:.2f} km, {frames} frames")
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

    drape = sub.add_parser(
        "drape",
        help="render a dataset from a real aerial photo",
        description="Render RGB-D ground drives from a real aerial photo (draped on the terrain, vegetation "
        "raised) and write them as a dataset: manifest, map, bags, contact sheet.",
        epilog=DRAPE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    drape.add_argument("--map", type=Path, required=True, metavar="IMAGE", help="the aerial photo")
    drape.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    drape.add_argument("--height", type=Path, metavar="RASTER", help="canopy height / surface / terrain raster (any CRS)")
    drape.add_argument(
        "--height-kind",
        choices=("chm", "dsm", "terrain"),
        default="chm",
        help="what --height holds: chm = object heights above ground (default), dsm = surface elevations "
        "(ground = lower envelope), terrain = ground elevations (objects then come from the photo)",
    )
    drape.add_argument(
        "--height-scale", type=float, default=1.0, metavar="M", help="metres per unit of --height (default: 1)"
    )
    drape.add_argument("--crs", metavar="CRS", help="CRS of an image with a world file but no CRS (e.g. EPSG:4326)")
    drape.add_argument("--res", type=float, metavar="M", help="metres per pixel of a plain image (with --anchor)")
    drape.add_argument(
        "--anchor", metavar="LAT,LON[@COL,ROW]", help="where a plain image's centre (or pixel COL,ROW) lies, WGS 84"
    )
    drape.add_argument(
        "--map-res", type=float, default=0.3, metavar="M", help="photos finer than this are downsampled to it (default: 0.3)"
    )
    drape.add_argument("--routes", type=int, default=6, help="routes: 1 seen-test and 1 unseen-test per 6, the rest train (default: 6)")
    drape.add_argument("--route-length-m", type=float, default=400.0, help="length of each route ±10 %% (default: 400)")
    drape.add_argument(
        "--margin-m", type=float, default=60.0, help="routes keep this far from the map's edge where it allows (default: 60)"
    )
    drape.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    drape.add_argument("--workers", type=int, default=2, help="rendering processes (default: 2)")
    drape.add_argument("--overwrite", action="store_true", help="replace a dataset already in DIR")
    drape.add_argument("--quiet", action="store_true", help="no progress bars")
    drape.set_defaults(func=run_drape)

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
