"""A contact sheet of a generated world: the orthophoto with the trails and routes, and sample frames.

Written with every world so a person can judge it at a glance: routes coloured by split, the trail
network coloured by region, and sample ground RGB and depth frames whose positions and headings are
marked on the map. matplotlib is imported inside the function (the library never imports it at
module level) and drawn through its Agg canvas (no pyplot state).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bevpf_core.data.world.aerial import Orthophoto
from bevpf_core.data.world.assets import WorldAssets
from bevpf_core.data.world.render import single_threaded
from bevpf_core.data.world.routes import Route
from bevpf_core.data.world.trails import REGION_NONE, REGION_TRAIN, REGION_UNSEEN

__all__ = ["SPLIT_COLOURS", "pick_samples", "write_contact_sheet"]

SPLIT_COLOURS = {"train": "#1f77b4", "seen_test": "#ff7f0e", "unseen_test": "#d62728"}
_REGION_COLOURS = {REGION_TRAIN: "#9ecae1", REGION_UNSEEN: "#fcbba1", REGION_NONE: "#d9d9d9"}
_MAP_MAX_PX = 1600


def pick_samples(routes: list[Route], count: int = 6) -> list[tuple[int, int]]:
    """(route index, frame index) of `count` sample frames spread over the splits and the routes."""
    by_split = {split: [i for i, r in enumerate(routes) if r.split == split] for split in SPLIT_COLOURS}
    order: list[int] = []
    while len(order) < len(routes):
        for split in SPLIT_COLOURS:
            pending = [i for i in by_split[split] if i not in order]
            if pending:
                order.append(pending[0])
    samples = []
    fractions = (0.35, 0.7, 0.15, 0.55, 0.85)
    for k in range(count):
        route = order[k % len(order)]
        frac = fractions[(k // len(order)) % len(fractions)]
        samples.append((route, int(frac * (len(routes[route].t_s) - 1))))
    return samples


def write_contact_sheet(
    path: Path | str, assets: WorldAssets, ortho: Orthophoto, routes: list[Route], count: int = 6
) -> Path:
    """Draw the contact sheet PNG.

    Args:
        path: the PNG to write.
        assets: the world prepared for rendering (to render the sample frames).
        ortho: the orthophoto.
        routes: the routes.
        count: number of sample frames.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    world = assets.world
    width_m, height_m = world.size_m
    scale = min(1.0, _MAP_MAX_PX / max(ortho.image.shape[:2]))
    small = (
        cv2.resize(ortho.image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else ortho.image
    )

    samples = pick_samples(routes, count)
    renderer = assets.renderer()
    frames = []
    with single_threaded():
        for route_index, frame_index in samples:
            pose = routes[route_index].pose_local[frame_index]
            frames.append(renderer.render(pose))
    cam = renderer.camera
    max_depth = cam.max_depth_m

    cols = 3
    rows = int(np.ceil(count / cols))
    fig = Figure(figsize=(22, 11), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.04, right=0.97, top=0.95, bottom=0.05)
    grid = fig.add_gridspec(2 * rows, 1 + cols, width_ratios=[3.1] + [1.0] * cols, wspace=0.06, hspace=0.18)
    ax = fig.add_subplot(grid[:, 0])
    ax.imshow(small, extent=(0, width_m, 0, height_m), origin="upper", interpolation="bilinear")
    for line, region in zip(world.trails.polylines, world.trails.edge_region, strict=True):
        ax.plot(line[:, 0], line[:, 1], color=_REGION_COLOURS[int(region)], lw=0.8, alpha=0.8, zorder=1)
    for route in routes:
        colour = SPLIT_COLOURS[route.split]
        ax.plot(route.path_xy[:, 0], route.path_xy[:, 1], color=colour, lw=2.0, alpha=0.9, zorder=2)
        ax.plot(*route.path_xy[0], marker="o", color=colour, ms=6, mec="white", zorder=3)
        ax.annotate(
            route.name.replace("route_", "r"),
            route.path_xy[0],
            color="white",
            fontsize=8,
            xytext=(4, 4),
            textcoords="offset points",
            zorder=4,
        )
    arrow = 0.025 * max(width_m, height_m)
    for k, (route_index, frame_index) in enumerate(samples):
        x, y, yaw = routes[route_index].pose_local[frame_index]
        ax.annotate(
            "",
            (x + arrow * np.cos(yaw), y + arrow * np.sin(yaw)),
            (x, y),
            arrowprops={"arrowstyle": "-|>", "color": "yellow", "lw": 2},
            zorder=5,
        )
        ax.plot(x, y, "o", ms=14, mfc="black", mec="yellow", mew=2, zorder=6)
        ax.text(x, y, str(k + 1), color="yellow", ha="center", va="center", fontsize=9, weight="bold", zorder=7)
    for split, colour in SPLIT_COLOURS.items():
        n = sum(r.split == split for r in routes)
        ax.plot([], [], color=colour, lw=3, label=f"{split} ({n})")
    ax.plot([], [], color=_REGION_COLOURS[REGION_TRAIN], lw=1.5, label="trails: train region")
    ax.plot([], [], color=_REGION_COLOURS[REGION_UNSEEN], lw=1.5, label="trails: unseen region")
    ax.legend(loc="lower left", fontsize=9, framealpha=0.85)
    ax.set_xlim(0, width_m)
    ax.set_ylim(0, height_m)
    ax.set_xlabel(f"east of {world.origin_utm[0]:.0f} E [m]")
    ax.set_ylabel(f"north of {world.origin_utm[1]:.0f} N [m]")
    cfg = world.config
    ax.set_title(
        f"world '{cfg.name}' seed {world.seed} — EPSG:{cfg.epsg}, {width_m:.0f}×{height_m:.0f} m at "
        f"{cfg.aerial_res_m_per_px} m/px — aerial: {cfg.aerial.season}, sun {cfg.aerial.sun_azimuth_deg:.0f}°/"
        f"{cfg.aerial.sun_elevation_deg:.0f}°; ground: {cfg.ground.season}, sun {cfg.ground.sun_azimuth_deg:.0f}°/"
        f"{cfg.ground.sun_elevation_deg:.0f}°",
        fontsize=10,
    )
    for k, ((route_index, frame_index), (rgb, depth)) in enumerate(zip(samples, frames, strict=True)):
        r, c = divmod(k, cols)
        a_rgb = fig.add_subplot(grid[2 * r, 1 + c])
        a_rgb.imshow(rgb)
        route = routes[route_index]
        a_rgb.set_title(f"{k + 1}: {route.name} ({route.split}) frame {frame_index}", fontsize=9)
        a_dep = fig.add_subplot(grid[2 * r + 1, 1 + c])
        shown = np.where(depth > 0, depth, np.nan)
        im = a_dep.imshow(shown, cmap="turbo", vmin=0.0, vmax=max_depth)
        a_dep.set_title(f"depth (0–{max_depth:.0f} m, white: invalid)", fontsize=8)
        for a in (a_rgb, a_dep):
            a.set_xticks([])
            a.set_yticks([])
    fig.colorbar(im, ax=fig.axes[-1], fraction=0.046, pad=0.02)
    path = Path(path)
    fig.savefig(path, dpi=100)
    return path
