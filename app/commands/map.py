"""`bevpf map`: convert an orthophoto once into a UTM Cloud-Optimized GeoTIFF, and describe a map."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

NAME = "map"
HELP = "Prepare an orthophoto (any CRS, any size) as a UTM Cloud-Optimized GeoTIFF, or describe a map."

PREPARE_EPILOG = """\
Converts SRC (an 8-bit RGB, RGBA, grey or grey + alpha GeoTIFF in any CRS) into OUT, a north-up
GeoTIFF in the WGS 84 UTM zone of its centre (or its own UTM zone), tiled 512 px, with overviews down
to one tile (average resampling) and an alpha band for pixels without data. The conversion streams
window by window, so memory stays bounded whatever the map's size. Maps prepared this way open at once
and are read by windows: the console, the filter and global search read only what they show or score.

--res: "auto" keeps a UTM map's resolution and puts any other at 0.3 m/px; "native" keeps the true
ground size of the source pixels; a number sets it (metres per pixel).

Examples:
  bevpf map prepare ranch_wgs84.tif --out maps/ranch.tif
  bevpf map prepare county_mosaic.tif --out maps/county.tif --res 0.3 --compress jpeg
  bevpf map info maps/ranch.tif
"""


def _resolution(text: str) -> float | str | None:
    if text == "auto":
        return "auto"
    if text == "native":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, native or metres per pixel, got {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"the resolution must be a positive number of metres, got {text!r}")
    return value


def run_prepare(args: argparse.Namespace) -> int:
    from bevpf_core.geo.prepare import prepare_map

    start = time.perf_counter()
    prepared = prepare_map(args.source, args.out, res_m_per_px=args.res, compress=args.compress,
                           progress=not args.quiet)
    height, width = prepared.shape
    area_km2 = height * width * prepared.res_m_per_px**2 / 1e6
    size_mb = prepared.path.stat().st_size / 2**20
    print(f"{prepared.path}: {width} × {height} px at {prepared.res_m_per_px:.4g} m/px ({area_km2:.2f} km²), "
          f"EPSG:{prepared.epsg}, overviews {'/'.join(map(str, prepared.overviews)) or 'none'}, "
          f"{size_mb:.1f} MiB, {'reprojected' if prepared.reprojected else 'copied'} in "
          f"{time.perf_counter() - start:.1f} s")
    return 0


def run_info(args: argparse.Namespace) -> int:
    from bevpf_core.geo.geotiff import choose_target, inspect_geotiff, open_geotiff
    from bevpf_core.geo.utm import utm_zone_name

    with open_geotiff(args.path) as ds:
        info = inspect_geotiff(ds, args.path)
        epsg, _ = choose_target(ds, info, args.path, "auto")
        t, width, height = ds.transform, ds.width, ds.height
        tiled = ds.profile.get("tiled", False)
        block = ds.block_shapes[0]
    west, north = t.c, t.f
    print(f"{args.path}")
    print(f"  grid:      {width} × {height} px, pixel {abs(t.a):.4g} × {abs(t.e):.4g} (CRS units), CRS {info.crs_name}"
          f"{f' (UTM {utm_zone_name(info.epsg)})' if info.epsg else ''}")
    if info.epsg is not None and info.north_up_square:
        print(f"  extent:    {width * t.a / 1000:.3f} km × {height * t.a / 1000:.3f} km "
              f"({width * height * t.a**2 / 1e6:.2f} km²), UTM W {west:.1f} N {north:.1f}")
    print(f"  layout:    {'tiled' if tiled else 'stripped'} ({block[1]} × {block[0]} px blocks), overviews "
          f"{'/'.join(map(str, info.overviews)) or 'none'}")
    if epsg is None and tiled and info.overviews:
        print("  GeoMap.open reads it as it is, by windows, zoomed-out views from its overviews.")
    elif epsg is None:
        print("  GeoMap.open reads it as it is, by windows; zoomed-out views are slow without tiles and overviews: "
              f"`bevpf map prepare {args.path} --out MAP.tif`")
    else:
        print(f"  GeoMap.open converts it once to UTM EPSG:{epsg} (cached beside it); or convert it yourself: "
              f"`bevpf map prepare {args.path} --out MAP.tif`")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="map_command", metavar="SUBCOMMAND", required=True)
    prepare = sub.add_parser("prepare", help="convert a GeoTIFF into a UTM Cloud-Optimized GeoTIFF with overviews",
                             description="Convert a GeoTIFF into a UTM Cloud-Optimized GeoTIFF with overviews.",
                             epilog=PREPARE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    prepare.add_argument("source", type=Path, metavar="SRC", help="the orthophoto GeoTIFF (any CRS, any size)")
    prepare.add_argument("--out", type=Path, required=True, metavar="MAP.tif", help="the COG to write")
    prepare.add_argument("--res", type=_resolution, default="auto", metavar="auto|native|M",
                         help="output resolution (default: %(default)s)")
    prepare.add_argument("--compress", choices=("deflate", "jpeg"), default="deflate",
                         help="tile compression: lossless deflate or JPEG, ~10x smaller (default: %(default)s)")
    prepare.add_argument("--quiet", action="store_true", help="no progress bar")
    prepare.set_defaults(func=run_prepare)
    info = sub.add_parser("info", help="describe a map: grid, extent, overviews, how it is read",
                          description="Describe a map: grid, extent, overviews, how it is read.")
    info.add_argument("path", type=Path, metavar="MAP.tif", help="the orthophoto GeoTIFF")
    info.set_defaults(func=run_info)
