"""Routes over the open ground of a draped photo, and the train / unseen regions they keep to.

The planning grid is the map at `plan_res_m` (≥ the map's resolution). A cell is *free* when it is
valid photo, at least `clearance_m` from any raised object (vegetation or object higher than
`obstacle_height_m`) and at least `margin_m` from the map's edge. Moving costs the distance driven
times `1 + 3 · exp(−(d − clearance) / 4 m)`, with d the distance to the nearest obstacle, so routes
prefer open ground to skirting trees.

Regions: a straight line through the free area, at a random angle, splits it into a *train* region
and an *unseen* region (`unseen_frac` of the free cells), with a band of `gap_m` between them that no
route enters. `train` and `seen_test` routes drive in the train region, `unseen_test` routes in the
unseen one, so no train route enters the area of an unseen-test route.

A route chains shortest paths (Dijkstra on the 8-connected grid, `scipy.sparse.csgraph`) between
random free waypoints 60–200 m apart, each turning at most ~100° from the last leg's direction where
possible, until it is long enough; `bevpf_core.data.world.routes.drive_path` then rounds its corners,
adds a slow lateral wander and a speed profile (cruise speed drawn in `DriveConfig.cruise_speed_mps`,
lateral-acceleration and braking limits, starting and ending at rest) and samples it at the camera
rate.

Convention: map-local metres (UTM − `GeoMap.origin_utm`; x east, y north); headings counter-clockwise
from east, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from bevpf_core.data.world.presets import DriveConfig
from bevpf_core.data.world.raster import stream_rng
from bevpf_core.data.world.routes import drive_path

__all__ = ["REGION_NONE", "REGION_TRAIN", "REGION_UNSEEN", "DrapeRoute", "PlanGrid", "make_plan_grid", "plan_routes"]

REGION_NONE, REGION_TRAIN, REGION_UNSEEN = 0, 1, 2
_LEG_M = (60.0, 200.0)
_MAX_TURN_RAD = np.radians(100.0)
_EXTRA_M = 40.0  # extra centreline planned, as rounding the corners shortens the driven path
_MAX_LEGS = 40
_CORRIDOR_M = 15.0  # a route needs about this width of open ground per metre of length


@dataclass(frozen=True)
class DrapeRoute:
    """One drive over the draped photo.

    Attributes:
        name: e.g. "route_03".
        split: "train", "seen_test" or "unseen_test".
        waypoints_local: (K, 2) float64 map-local waypoints the route was planned through.
        path_xy: (P, 2) float64 map-local driven path, 0.5 m apart.
        t_s: (F,) float64 frame times from the start, at the camera rate.
        pose_local: (F, 3) float64 map-local (x, y, θ) at each frame.
        speed_mps: (F,) float64 speed at each frame.
        length_m: length of the driven path.
    """

    name: str
    split: str
    waypoints_local: np.ndarray
    path_xy: np.ndarray
    t_s: np.ndarray
    pose_local: np.ndarray
    speed_mps: np.ndarray
    length_m: float

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


@dataclass(frozen=True)
class PlanGrid:
    """The planning grid over the map (north-up, row 0 north).

    Attributes:
        res_m: cell side, metres.
        free: (h, w) bool drivable cells.
        cost: (h, w) float32 cost per metre (≥ 1) of the free cells.
        region: (h, w) int8 `REGION_TRAIN`, `REGION_UNSEEN` or `REGION_NONE` (not free, or in the gap).
        half_size_m: (half width, half height) of the map, metres (cell (0, 0)'s NW corner is at
            map-local (−half width, +half height)).
        margin_m: the edge margin used.
        split_normal: (2,) unit normal of the region line; unseen cells lie at `(p · n) > split_offset_m`.
        split_offset_m: the line's offset (the unseen side starts at `offset + gap/2`).
    """

    res_m: float
    free: np.ndarray
    cost: np.ndarray
    region: np.ndarray
    half_size_m: tuple[float, float]
    margin_m: float
    split_normal: np.ndarray
    split_offset_m: float

    def cell_centres(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(N, 2) map-local centres of cells (rows, cols)."""
        x = -self.half_size_m[0] + (np.asarray(cols) + 0.5) * self.res_m
        y = self.half_size_m[1] - (np.asarray(rows) + 0.5) * self.res_m
        return np.stack([x, y], axis=-1)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of map-local points (N, 2), clipped to the grid."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        cols = np.clip(((xy[:, 0] + self.half_size_m[0]) / self.res_m).astype(int), 0, self.free.shape[1] - 1)
        rows = np.clip(((self.half_size_m[1] - xy[:, 1]) / self.res_m).astype(int), 0, self.free.shape[0] - 1)
        return rows, cols


def make_plan_grid(
    valid: np.ndarray,
    object_m: np.ndarray,
    res_m_per_px: float,
    rng: np.random.Generator,
    *,
    plan_res_m: float = 1.5,
    margin_m: float = 60.0,
    clearance_m: float = 2.0,
    obstacle_height_m: float = 0.4,
    unseen_frac: float = 0.35,
    gap_m: float = 30.0,
) -> PlanGrid:
    """The free cells, costs and regions of a map (see the module docstring).

    Args:
        valid: (H, W) bool valid photo pixels. object_m: (H, W) float32 object heights, metres.
        res_m_per_px: the map's pixel side. rng: draws the region line's angle.
        plan_res_m: cell side of the planning grid (at least the map's resolution).
        margin_m: free cells keep this distance from the map's edge (and from invalid photo).
        clearance_m: free cells keep this distance from obstacles.
        obstacle_height_m: objects higher than this are obstacles.
        unseen_frac: share of the free cells in the unseen region.
        gap_m: width of the band between the regions that no route enters.

    Returns:
        The `PlanGrid`.
    """
    res = float(res_m_per_px)
    plan_res = max(float(plan_res_m), res)
    h, w = valid.shape
    blocked = (object_m > obstacle_height_m) | ~valid
    # Distances on the fine grid, then the minimum over each coarse cell (conservative).
    d_obstacle = ndi.distance_transform_edt(~blocked) * res if blocked.any() else np.full((h, w), 1e6)
    d_invalid = ndi.distance_transform_edt(valid) * res if (~valid).any() else np.full((h, w), 1e6)
    gh, gw = max(1, int(h * res / plan_res)), max(1, int(w * res / plan_res))
    rows = np.minimum((np.arange(gh * 4) / 4 + 0.125) * plan_res / res, h - 1).astype(int)
    cols = np.minimum((np.arange(gw * 4) / 4 + 0.125) * plan_res / res, w - 1).astype(int)

    def coarse_min(a: np.ndarray) -> np.ndarray:
        s = a[np.ix_(rows, cols)]  # 4 × 4 samples per coarse cell
        return s.reshape(gh, 4, gw, 4).min(axis=(1, 3))

    d_obs = coarse_min(d_obstacle)
    d_inv = coarse_min(d_invalid)
    half = (w * res / 2.0, h * res / 2.0)
    r_idx, c_idx = np.mgrid[0:gh, 0:gw]
    cx = -half[0] + (c_idx + 0.5) * plan_res
    cy = half[1] - (r_idx + 0.5) * plan_res
    d_edge = np.minimum.reduce([cx + half[0], half[0] - cx, cy + half[1], half[1] - cy])
    free = (d_obs >= clearance_m) & (np.minimum(d_edge, d_inv) >= margin_m)
    cost = (1.0 + 3.0 * np.exp(-np.maximum(d_obs - clearance_m, 0.0) / 4.0)).astype(np.float32)
    region = np.zeros((gh, gw), np.int8)
    angle = float(rng.uniform(-np.pi, np.pi))
    normal = np.array([np.cos(angle), np.sin(angle)])
    offset = 0.0
    if free.any():
        s = cx * normal[0] + cy * normal[1]
        offset = float(np.quantile(s[free], 1.0 - unseen_frac))
        region[free & (s > offset + gap_m / 2)] = REGION_UNSEEN
        region[free & (s < offset - gap_m / 2)] = REGION_TRAIN
    return PlanGrid(plan_res, free, cost, region, half, float(margin_m), normal, offset)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    labels, count = ndi.label(mask, structure=np.ones((3, 3)))
    if count == 0:
        return mask
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def _graph(cells: np.ndarray, cost: np.ndarray, res: float):
    """Sparse 8-connected graph over the True cells of `cells`; returns (graph, node index grid)."""
    h, w = cells.shape
    index = np.full((h, w), -1, np.int64)
    rr, cc = np.nonzero(cells)
    index[rr, cc] = np.arange(len(rr))
    src, dst, weight = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rr + dr, cc + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        ok[ok] &= cells[r2[ok], c2[ok]]
        a = index[rr[ok], cc[ok]]
        b = index[r2[ok], c2[ok]]
        step = res * np.hypot(dr, dc)
        wgt = step * 0.5 * (cost[rr[ok], cc[ok]] + cost[r2[ok], c2[ok]])
        src += [a, b]
        dst += [b, a]
        weight += [wgt, wgt]
    n = len(rr)
    graph = coo_matrix((np.concatenate(weight), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)).tocsr()
    return graph, index, np.stack([rr, cc], axis=1)


def _segment_free(grid: PlanGrid, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the straight segment a → b (map-local, (2,)) stays on free cells of the same region
    (sampled every half cell)."""
    steps = max(2, int(np.ceil(np.linalg.norm(b - a) / (0.5 * grid.res_m))) + 1)
    rows, cols = grid.cell_of(a + np.linspace(0.0, 1.0, steps)[:, None] * (b - a))
    region = grid.region[rows, cols]
    return bool(grid.free[rows, cols].all() and (region == region[0]).all())


def _straighten(grid: PlanGrid, leg: np.ndarray) -> np.ndarray:
    """A grid path (P, 2) with its 8-connected staircase pulled taut: from each kept point, jump to the
    farthest later point the straight line to which stays on free ground ("string pulling")."""
    out = [leg[0]]
    i = 0
    while i < len(leg) - 1:
        j = len(leg) - 1
        while j > i + 1 and not _segment_free(grid, leg[i], leg[j]):
            j = max(i + 1, i + (j - i) // 2) if j - i > 8 else j - 1
        out.append(leg[j])
        i = j
    return np.asarray(out)


def _plan_centreline(
    grid: PlanGrid, target_m: float, rng: np.random.Generator, graph_data
) -> tuple[np.ndarray, np.ndarray]:
    """A chain of shortest paths between random waypoints of a region's graph, at least `target_m` long
    (as far as the region allows). Returns (centreline (P, 2), waypoints (K, 2)), map-local."""
    graph, _, nodes = graph_data
    centres = grid.cell_centres(nodes[:, 0], nodes[:, 1])
    current = int(rng.integers(len(nodes)))
    waypoints = [centres[current]]
    line = [centres[current][None]]
    total = 0.0
    direction = None
    for _ in range(_MAX_LEGS):
        if total >= target_m:
            break
        dist, pred = dijkstra(graph, indices=current, return_predecessors=True)
        straight = np.linalg.norm(centres - centres[current], axis=1)
        reach = np.isfinite(dist) & (straight >= _LEG_M[0]) & (straight <= _LEG_M[1])
        if direction is not None:
            vec = centres - centres[current]
            cosang = (vec @ direction) / np.maximum(straight, 1e-9)
            ahead = reach & (cosang >= np.cos(_MAX_TURN_RAD))
            if ahead.any():
                reach = ahead
        if not reach.any():
            reach = np.isfinite(dist) & (straight >= 30.0)
            if not reach.any():
                break
        # Prefer paths that are nearly straight (detour ratio near 1): fewer loops around obstacles.
        cand = np.flatnonzero(reach)
        ratio = dist[cand] / np.maximum(straight[cand], 1e-9)
        weights = 1.0 / ratio**4
        nxt = int(cand[rng.choice(len(cand), p=weights / weights.sum())])
        chain = [nxt]
        while chain[-1] != current:
            chain.append(int(pred[chain[-1]]))
        chain.reverse()
        leg = _straighten(grid, centres[chain])
        line.append(leg[1:])
        total += float(np.linalg.norm(np.diff(leg, axis=0), axis=1).sum())
        direction = leg[-1] - leg[max(0, len(leg) - 1 - int(20.0 / grid.res_m))]
        direction = direction / max(np.linalg.norm(direction), 1e-9)
        current = nxt
        waypoints.append(centres[current])
    return np.concatenate(line), np.asarray(waypoints)


def plan_routes(
    grid: PlanGrid,
    counts: dict[str, int],
    length_m: float,
    drive: DriveConfig,
    rate_hz: float,
    seed: int,
    *,
    map_name: str = "map",
) -> list[DrapeRoute]:
    """Plan the routes: train first, then seen-test, then unseen-test (`route_00`, `route_01`, …).

    Each route draws from its own stream (`drape/route/<index>`), so a route does not depend on the
    order in which the routes are rendered.

    Args:
        grid: the planning grid.
        counts: routes per split, e.g. ``{"train": 4, "seen_test": 1, "unseen_test": 1}``.
        length_m: target length of every route (a route is drawn within ±10 % of it).
        drive: speeds and accelerations (`DriveConfig.cruise_speed_mps` etc.).
        rate_hz: frame rate.
        seed: the seed.
        map_name: names the map in error messages.

    Raises:
        ValueError: a region has no free ground, or less than `length_m` × 15 m of it (room for the
            route without driving the same ground over and over), or its route ends shorter than
            half the length asked (the message gives the free area and suggests shorter routes or
            a smaller margin).
    """
    plan = (
        ["train"] * counts.get("train", 0)
        + ["seen_test"] * counts.get("seen_test", 0)
        + ["unseen_test"] * counts.get("unseen_test", 0)
    )
    graphs = {}
    cell_area = grid.res_m**2
    for region in (REGION_TRAIN, REGION_UNSEEN):
        needed = any((s == "unseen_test") == (region == REGION_UNSEEN) for s in plan)
        if not needed:
            continue
        cells = _largest_component(grid.region == region)
        name = "unseen" if region == REGION_UNSEEN else "train"
        if cells.sum() < 2:
            raise ValueError(
                f"{map_name}: the {name} region has no open ground at least {grid.margin_m:.0f} m from the "
                f"map's edge and clear of trees (free area {grid.free.sum() * cell_area / 1e4:.2f} ha); "
                "use a larger map, a smaller --margin-m or fewer obstacles"
            )
        graphs[region] = _graph(cells, grid.cost, grid.res_m)
    for split in dict.fromkeys(plan):
        region = REGION_UNSEEN if split == "unseen_test" else REGION_TRAIN
        area_m2 = float(len(graphs[region][2])) * cell_area
        if length_m > area_m2 / _CORRIDOR_M:
            raise ValueError(
                f"{map_name}: the {split} region has {area_m2 / 1e4:.2f} ha of open ground at least "
                f"{grid.margin_m:.0f} m from the map's edge, room for about {area_m2 / _CORRIDOR_M:.0f} m of "
                f"route without driving the same ground twice, not {length_m:.0f} m; use shorter routes "
                "(--route-length-m), a smaller --margin-m or a larger map"
            )
    routes = []
    for index, split in enumerate(plan):
        rng = stream_rng(seed, f"drape/route/{index}")
        region = REGION_UNSEEN if split == "unseen_test" else REGION_TRAIN
        target = float(length_m * rng.uniform(0.9, 1.1))
        line, waypoints = _plan_centreline(grid, target + _EXTRA_M, rng, graphs[region])
        path, t_s, pose, speed = drive_path(line, drive, rate_hz, rng, length_m=target)
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        if length < 0.5 * length_m or len(t_s) < 2:
            area = (grid.region == region).sum() * cell_area / 1e4
            raise ValueError(
                f"{map_name}: the {split} region ({area:.2f} ha of open ground) holds a route of only "
                f"{length:.0f} m, not {length_m:.0f} m; use shorter routes (--route-length-m), a smaller "
                "--margin-m or a larger map"
            )
        routes.append(DrapeRoute(f"route_{index:02d}", split, waypoints, path, t_s, pose, speed, length))
    return routes

