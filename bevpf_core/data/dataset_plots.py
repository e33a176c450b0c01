"""The drawings of a dataset check: ground-truth tracks on their maps, and a contact sheet of sample frames.

`draw_tracks` and `draw_contact_sheet` draw a `dataset_check.check_dataset` report (`dataset_report`)
as PNG files, what `bevpf dataset check` writes beside `check.json`. matplotlib is imported inside
them, through its Agg canvas, never at module level.

Usage::

    report = check_dataset(dataset, sources_dir, static_problems=static)
    draw_tracks(report, "check/tracks.png")
    draw_contact_sheet(report, "check/contact_sheet.png")

Convention:
    Tracks are drawn in metres from each map's south-west corner (x east, y north), over the map
    shrunk to ≤ 1600 px; depth in metres, invalid (0) pixels white.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bevpf_core.data.dataset_report import DatasetReport, MapReport, RecordingReport
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geo.utm import utm_zone_name

__all__ = ["draw_contact_sheet", "draw_tracks"]

_MAP_MAX_PX = 1600


def _split_colours(splits: Sequence[str]) -> dict[str, str]:
    """The world contact sheet's colours for the conventional splits, tab10 for the others."""
    from matplotlib import colormaps

    conventional = {"train": "#1f77b4", "seen_test": "#ff7f0e", "unseen_test": "#d62728"}
    others = [c for c in colormaps["tab10"].colors[3:]]
    colours: dict[str, str] = {}
    k = 0
    for split in splits:
        if split in conventional:
            colours[split] = conventional[split]
        else:
            r, g, b = others[k % len(others)]
            colours[split] = f"#{int(255 * r):02x}{int(255 * g):02x}{int(255 * b):02x}"
            k += 1
    return colours


def _map_backdrop(geomap: GeoMap) -> np.ndarray:
    """The map's image, shrunk to ≤ 1600 px (read from its overviews), invalid pixels light grey."""
    image, valid, _ = geomap.overview(2 * _MAP_MAX_PX)
    image[~valid] = (220, 220, 220)
    scale = min(1.0, _MAP_MAX_PX / max(image.shape[:2]))
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else image


def draw_tracks(report: DatasetReport, out_png: Path | str, *, maps: dict[str, GeoMap] | None = None) -> Path:
    """Draw every ground-truth track on its map, coloured by split (one subplot per map), as one PNG.

    Tracks are drawn in metres from each map's south-west corner; unusable recordings are dashed,
    a circle marks each start. Maps are reopened from `report.maps` (reprojections are cached)
    unless given.

    Args:
        report: a `check_dataset` report.
        out_png: the PNG to write (its folder is created).
        maps: already opened maps by key.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = [m.key for m in report.maps if any(r.map == m.key for r in report.recordings)] or [
        m.key for m in report.maps
    ]
    entries = {m.key: m for m in report.maps}
    colours = _split_colours(report.splits())
    cols = min(len(keys), 3) or 1
    rows = max(1, math.ceil(len(keys) / cols))
    fig = Figure(figsize=(7.5 * cols, 7.0 * rows), dpi=100)
    FigureCanvasAgg(fig)
    for k, key in enumerate(keys or [None]):
        ax = fig.add_subplot(rows, cols, k + 1)
        if key is None:
            ax.text(0.5, 0.5, "the manifest names no map", ha="center", va="center", transform=ax.transAxes)
            continue
        geomap = (maps or {}).get(key) or _reopen(entries[key])
        _draw_map_tracks(ax, key, geomap, entries[key], [r for r in report.recordings if r.map == key], colours)
    fig.suptitle(f"dataset '{report.name}': ground-truth tracks by split", fontsize=12)
    fig.tight_layout()
    path = Path(out_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _reopen(entry: MapReport) -> GeoMap | None:
    if entry.epsg is None:
        return None
    try:
        return GeoMap.open(entry.path)
    except (ValueError, OSError):
        return None


def _draw_map_tracks(
    ax: Any, key: str, geomap: GeoMap | None, entry: MapReport, recs: list[RecordingReport], colours: dict[str, str]
) -> None:
    if geomap is None:
        ax.text(0.5, 0.5, f"map {key!r} did not open:\n{entry.error}", ha="center", va="center", wrap=True,
                transform=ax.transAxes, fontsize=9)
        ax.set_title(f"map '{key}'")
        return
    west, south, east, north = geomap.bounds_utm
    ax.imshow(_map_backdrop(geomap), extent=(0, east - west, 0, north - south), origin="upper",
              interpolation="bilinear")
    off = []
    for r in recs:
        if r.track_utm is None or len(r.track_utm) == 0:
            off.append(f"{r.name} (no ground truth)")
            continue
        xy = r.track_utm - (west, south)
        style = "-" if r.usable else "--"
        ax.plot(xy[:, 0], xy[:, 1], style, color=colours[r.split], lw=2.0, alpha=0.95)
        ax.plot(*xy[0], "o", color=colours[r.split], ms=6, mec="white")
        ax.annotate(r.name, xy[0], color="white", fontsize=8, xytext=(4, 4), textcoords="offset points")
        if not r.inside_map:
            off.append(f"{r.name} (off the map)")
    for split, colour in colours.items():
        n = sum(r.split == split for r in recs)
        if n:
            ax.plot([], [], color=colour, lw=3, label=f"{split} ({n})")
    if any(not r.usable and r.track_utm is not None for r in recs):
        ax.plot([], [], "--", color="grey", lw=2, label="unusable")
    if recs:
        ax.legend(loc="lower left", fontsize=9, framealpha=0.85)
    ax.set_xlim(0, east - west)
    ax.set_ylim(0, north - south)
    ax.set_xlabel(f"east of {west:.0f} E [m]")
    ax.set_ylabel(f"north of {south:.0f} N [m]")
    title = f"map '{key}' — EPSG:{geomap.epsg} (UTM {utm_zone_name(geomap.epsg)}), {geomap.res_m_per_px:.2f} m/px"
    if off:
        title += "\nnot drawn on it: " + ", ".join(off)
    ax.set_title(title, fontsize=10)


def draw_contact_sheet(report: DatasetReport, out_png: Path | str) -> Path:
    """Draw the sample frames of every recording, RGB above depth, one row per recording, as one PNG.

    Recordings without frames to show (they did not open) are listed under the rows with the start
    of their first problem.

    Args:
        report: a `check_dataset` report (its recordings' `samples`).
        out_png: the PNG to write (its folder is created).

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = [r for r in report.recordings if r.samples]
    missing = [r for r in report.recordings if not r.samples]
    cols = max([len(r.samples) for r in shown] + [1])
    aspect = max([s.rgb.shape[0] / s.rgb.shape[1] for r in shown for s in r.samples] + [0.75])
    panel_w = 2.6
    row_h = 2 * panel_w * aspect + 0.7
    lines = [f"{r.name} ({r.split}): no frames — {_first_problem(r)}" for r in missing]
    if not report.recordings:
        lines = ["the dataset has no recordings"]
    footer_h = 0.2 * len(lines) + (0.3 if lines else 0.0)
    width = panel_w * cols + 1.2
    height = 0.6 + (row_h * len(shown) if shown else 0.8) + footer_h
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    depth_max = max([float(s.depth_m.max()) for r in shown for s in r.samples] + [1.0])
    if shown:
        grid = fig.add_gridspec(2 * len(shown), cols)
        depth_axes, image = [], None
        for row, r in enumerate(shown):
            for c, s in enumerate(r.samples):
                a_rgb = fig.add_subplot(grid[2 * row, c])
                a_rgb.imshow(s.rgb)
                a_rgb.set_title(f"{r.name} ({r.split}) frame {s.index}", fontsize=8)
                a_dep = fig.add_subplot(grid[2 * row + 1, c])
                image = a_dep.imshow(np.where(s.depth_m > 0, s.depth_m, np.nan), cmap="turbo", vmin=0.0,
                                     vmax=depth_max)
                a_dep.set_title(f"depth, {100 * s.depth_valid:.0f}% valid", fontsize=8)
                depth_axes.append(a_dep)
                for a in (a_rgb, a_dep):
                    a.set_xticks([])
                    a.set_yticks([])
        fig.colorbar(image, ax=depth_axes, shrink=0.6, label="depth [m] (white: invalid)")
    if lines:
        fig.get_layout_engine().set(rect=(0, footer_h / height, 1, 1 - footer_h / height))
        fig.text(0.01, 0.01, _shorten_lines(lines, int(14 * width)), fontsize=8, va="bottom", ha="left")
    fig.suptitle(f"dataset '{report.name}': sample frames", fontsize=11)
    path = Path(out_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _first_problem(r: RecordingReport) -> str:
    """The first line of the first problem, without its manifest / recording prefix."""
    if not r.problems:
        return "no frames"
    text = r.problems[0].split("\n", 1)[0]
    marker = f"recording {r.name!r}"
    text = text.split(marker, 1)[-1] if marker in text else text
    for noise in (f" ({r.path})", f"{r.path}: "):
        text = text.replace(noise, "")
    return text.lstrip(" ,:")


def _shorten_lines(lines: list[str], width: int) -> str:
    import textwrap

    return "\n".join(textwrap.shorten(line, width, placeholder=" …") for line in lines)
