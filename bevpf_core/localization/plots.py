"""A run's trajectories drawn on the orthophoto (PNG).

matplotlib is imported inside the function and drawn through a private Agg `Figure` (no pyplot), as in
`bevpf_core.evaluation.plots`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from bevpf_core.evaluation.trajectory import Trajectory
from bevpf_core.geo.geomap import GeoMap

__all__ = ["plot_run_on_map"]


def plot_run_on_map(
    geomap: GeoMap,
    trajectories: Mapping[str, Trajectory],
    path: str | Path,
    *,
    margin_m: float = 25.0,
    max_image_px: int = 1600,
    title: str | None = None,
    size_in: tuple[float, float] = (7.0, 7.0),
    dpi: int = 130,
) -> Path:
    """Draw trajectories over the part of the orthophoto they cover and write a PNG.

    Convention:
        North up, east right, equal scale. Axes are metres relative to the south-west corner of the
        drawn area, whose UTM coordinates are printed in the axis labels. A dot marks each start.

    Args:
        geomap: the orthophoto.
        trajectories: label → trajectory in the map's UTM zone (e.g. estimate, ground truth, dead reckoning).
        path: the PNG to write (its folder must exist).
        margin_m: map shown around the trajectories' bounding box, metres.
        max_image_px: the map is downsampled (by an integer stride) to at most this many pixels per side.
        title: optional figure title.
        size_in, dpi: figure size in inches and pixels per inch.

    Returns:
        `path` as a Path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not trajectories:
        raise ValueError("plot_run_on_map needs at least one trajectory")
    xy = np.concatenate([t.xy for t in trajectories.values() if len(t)], axis=0)
    if xy.size == 0:
        raise ValueError("plot_run_on_map: every trajectory is empty")
    lo = xy.min(axis=0) - margin_m
    hi = xy.max(axis=0) + margin_m
    # The map window on its pixel grid, clipped to the map.
    (c0, r1), (c1, r0) = geomap.utm_to_pixel(lo), geomap.utm_to_pixel(hi)
    height, width = geomap.shape
    c0, c1 = int(np.clip(np.floor(c0), 0, width)), int(np.clip(np.ceil(c1), 0, width))
    r0, r1 = int(np.clip(np.floor(r0), 0, height)), int(np.clip(np.ceil(r1), 0, height))
    origin = lo  # south-west corner of the drawn area (UTM)

    fig = Figure(figsize=size_in, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if c1 > c0 and r1 > r0:
        image, _, (c0, r0, c1, r1) = geomap.read_fitting(c0, r0, c1, r1, max_image_px)
        west, north = geomap.pixel_to_utm(np.array([c0, r0], dtype=np.float64))
        east, south = geomap.pixel_to_utm(np.array([c1, r1], dtype=np.float64))
        extent = (west - origin[0], east - origin[0], south - origin[1], north - origin[1])
        ax.imshow(image, extent=extent, origin="upper", interpolation="bilinear")
    styles = {"ground truth": dict(color="white", linestyle="--", linewidth=1.6)}
    palette = ["#ff3b30", "#ffcc00", "#34c759", "#0a84ff", "#bf5af2"]
    for k, (label, traj) in enumerate(trajectories.items()):
        if len(traj) == 0:
            continue
        local = traj.xy - origin  # float64 subtraction first: absolute UTM would lose the ticks
        style = styles.get(label, dict(color=palette[k % len(palette)], linewidth=1.4))
        (line,) = ax.plot(local[:, 0], local[:, 1], label=label, **style)
        ax.plot(local[0, 0], local[0, 1], "o", color=line.get_color(), markersize=5)
    ax.set_xlim(0.0, hi[0] - lo[0])
    ax.set_ylim(0.0, hi[1] - lo[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"easting − {origin[0]:.1f} [m]  (UTM {geomap.zone})")
    ax.set_ylabel(f"northing − {origin[1]:.1f} [m]")
    ax.legend(loc="best", framealpha=0.8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")
    return Path(path)
