"""The trail network: a planar graph of junctions joined by winding dirt trails.

Junctions are Poisson-disc samples; trails are the edges of their Delaunay triangulation's minimum
spanning tree plus a random share of the other Delaunay edges (which makes loops), without pairs of
trails leaving a junction at too small an angle. Each trail is a polyline that meanders smoothly
between its two junctions. A straight line splits the junctions into a *train* region and an
*unseen* region: a trail belongs to a region when both its junctions do, and trails that cross the
line belong to none. Routes of the train and seen-test splits use train-region trails only and
unseen-test routes unseen-region trails only, so no unseen-test route shares a trail with a train
route (`routes.py`).

Coordinates are world-local metres (see `raster`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial import Delaunay

from bevpf_core.data.world.presets import TrailConfig
from bevpf_core.data.world.raster import Grid

__all__ = [
    "DIST_UNIT_M",
    "REGION_NONE",
    "REGION_TRAIN",
    "REGION_UNSEEN",
    "TrailNetwork",
    "make_trail_network",
    "rasterize_trails",
]

REGION_TRAIN = 0
REGION_UNSEEN = 1
REGION_NONE = -1

_POLYLINE_STEP_M = 1.0
DIST_UNIT_M = 0.05
"""Metres per unit of the uint8 rasters of `rasterize_trails`."""
_MAX_SPLIT_TRIES = 64


@dataclass(frozen=True)
class TrailNetwork:
    """Junctions, trails and their regions.

    Attributes:
        nodes_xy: (N, 2) float64 junction positions.
        edges: (E, 2) int64 junction indices (a, b) of each trail.
        polylines: E arrays (K_e, 2) float64, each trail's centreline from junction a to junction b,
            points about 1 m apart.
        widths_m: (E,) float64 trail widths.
        node_region: (N,) int8 `REGION_TRAIN` or `REGION_UNSEEN`.
        edge_region: (E,) int8 region of each trail, `REGION_NONE` for trails joining the two regions.
    """

    nodes_xy: np.ndarray
    edges: np.ndarray
    polylines: tuple[np.ndarray, ...]
    widths_m: np.ndarray
    node_region: np.ndarray
    edge_region: np.ndarray

    @property
    def lengths_m(self) -> np.ndarray:
        """(E,) length of each trail's centreline."""
        return np.array([_polyline_length(p) for p in self.polylines])

    def incident(self, node: int) -> list[int]:
        """Trail indices that start or end at `node`."""
        return [int(e) for e in np.flatnonzero((self.edges[:, 0] == node) | (self.edges[:, 1] == node))]

    def oriented(self, edge: int, from_node: int) -> np.ndarray:
        """The centreline of `edge` running away from `from_node` (one of its junctions)."""
        a, b = self.edges[edge]
        if from_node == a:
            return self.polylines[edge]
        if from_node == b:
            return self.polylines[edge][::-1]
        raise ValueError(f"junction {from_node} is not an end of trail {edge} ({a}–{b})")

    def other_end(self, edge: int, node: int) -> int:
        a, b = self.edges[edge]
        return int(b if node == a else a)


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _poisson_disc(
    size_m: tuple[float, float], spacing_m: float, margin_m: float, rng: np.random.Generator
) -> np.ndarray:
    """Greedy dart throwing: candidates in random order, kept when ≥ spacing from all kept ones."""
    lo = np.array([margin_m, margin_m])
    hi = np.array(size_m) - margin_m
    area = float(np.prod(hi - lo))
    candidates = lo + rng.random((int(40 * area / spacing_m**2) + 50, 2)) * (hi - lo)
    kept: list[np.ndarray] = []
    for c in candidates:
        if not kept or np.min(np.sum((np.asarray(kept) - c) ** 2, axis=1)) >= spacing_m**2:
            kept.append(c)
    return np.asarray(kept, dtype=np.float64)


def _edge_angle(nodes: np.ndarray, a: int, b: int) -> float:
    d = nodes[b] - nodes[a]
    return float(np.arctan2(d[1], d[0]))


def _select_edges(nodes: np.ndarray, config: TrailConfig, rng: np.random.Generator) -> np.ndarray:
    tri = Delaunay(nodes)
    pairs = set()
    for simplex in tri.simplices:
        for i in range(3):
            a, b = sorted((int(simplex[i]), int(simplex[(i + 1) % 3])))
            pairs.add((a, b))
    cand = np.array(sorted(pairs), dtype=np.int64)
    length = np.linalg.norm(nodes[cand[:, 0]] - nodes[cand[:, 1]], axis=1)
    n = len(nodes)
    mst = minimum_spanning_tree(coo_matrix((length, (cand[:, 0], cand[:, 1])), shape=(n, n))).tocoo()
    in_mst = {(min(a, b), max(a, b)) for a, b in zip(mst.row.tolist(), mst.col.tolist(), strict=True)}
    is_mst = np.array([(int(a), int(b)) in in_mst for a, b in cand])
    keep = is_mst | ((rng.random(len(cand)) < config.extra_edge_frac) & (length <= config.max_edge_m))
    # Drop the longer non-tree trail of any pair that leaves a junction at too small an angle.
    min_angle = np.radians(config.min_junction_angle_deg)
    order = np.argsort(length)
    for e in order[::-1]:
        if not keep[e] or is_mst[e]:
            continue
        a, b = cand[e]
        for node, other in ((a, b), (b, a)):
            theta = _edge_angle(nodes, node, other)
            for f in np.flatnonzero(keep & ((cand[:, 0] == node) | (cand[:, 1] == node))):
                if f == e:
                    continue
                g = cand[f, 1] if cand[f, 0] == node else cand[f, 0]
                diff = abs((theta - _edge_angle(nodes, node, g) + np.pi) % (2 * np.pi) - np.pi)
                if diff < min_angle:
                    keep[e] = False
                    break
            if not keep[e]:
                break
    return cand[keep]


def _meander(a: np.ndarray, b: np.ndarray, config: TrailConfig, rng: np.random.Generator) -> np.ndarray:
    """A smooth polyline from a to b: a sum of sine modes across the chord, tapered at both ends."""
    chord = b - a
    length = float(np.linalg.norm(chord))
    count = max(2, int(np.ceil(length / _POLYLINE_STEP_M)) + 1)
    s = np.linspace(0.0, length, count)
    offset = np.zeros(count)
    for k in range(1, 6):
        amp = rng.normal(0.0, config.wiggle_frac * length / k**1.5)
        offset += amp * np.sin(k * np.pi * s / length)
    taper = (1.0 - np.exp(-s / 12.0)) * (1.0 - np.exp(-(length - s) / 12.0))
    offset *= taper
    tangent = chord / length
    normal = np.array([-tangent[1], tangent[0]])
    return a + s[:, None] * tangent + offset[:, None] * normal


def _largest_component(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """(N,) bool: the nodes of the largest connected component of the graph `edges` (E, 2)."""
    if len(edges) == 0:
        return np.zeros(num_nodes, bool)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_nodes, num_nodes))
    _, labels = connected_components(graph, directed=False)
    used = np.unique(edges)
    counts = np.bincount(labels[used], minlength=labels.max() + 1)
    return labels == int(np.argmax(counts))


def make_trail_network(config: TrailConfig, size_m: tuple[float, float], rng: np.random.Generator) -> TrailNetwork:
    """Junctions, trails and the train/unseen split of a world.

    The split line's direction is drawn at random and its position puts `unseen_frac` of the junctions
    on the unseen side; a region keeps only the largest connected part of its trails (others join no
    region). Draws are repeated until both regions have a loop (so routes need not end in a dead end).

    Raises:
        ValueError: when no split with a loop in each region is found (the world is too small for
            the junction spacing).
    """
    nodes = _poisson_disc(size_m, config.node_spacing_m, config.margin_m, rng)
    if len(nodes) < 8:
        raise ValueError(
            f"trails: only {len(nodes)} junctions fit {size_m} m at node_spacing_m={config.node_spacing_m}; "
            "at least 8 are needed"
        )
    edges = _select_edges(nodes, config, rng)
    polylines = tuple(_meander(nodes[a], nodes[b], config, rng) for a, b in edges)
    widths = rng.uniform(config.width_m[0], config.width_m[1], len(edges))
    centre = np.asarray(size_m) / 2.0
    for _ in range(_MAX_SPLIT_TRIES):
        phi = rng.uniform(0.0, 2 * np.pi)
        proj = (nodes - centre) @ np.array([np.cos(phi), np.sin(phi)])
        unseen = proj > np.quantile(proj, 1.0 - config.unseen_frac)
        node_region = np.where(unseen, REGION_UNSEEN, REGION_TRAIN).astype(np.int8)
        edge_region = np.full(len(edges), REGION_NONE, np.int8)
        ok = True
        for region in (REGION_TRAIN, REGION_UNSEEN):
            inside = (node_region[edges[:, 0]] == region) & (node_region[edges[:, 1]] == region)
            main = _largest_component(len(nodes), edges[inside])
            members = inside & main[edges[:, 0]] & main[edges[:, 1]]
            edge_region[members] = region
            # A connected graph with at least as many edges as nodes has a cycle.
            ok &= bool(members.sum() >= main.sum() and members.sum() >= 3)
        if ok:
            return TrailNetwork(nodes, edges, polylines, widths, node_region, edge_region)
    raise ValueError(
        f"trails: no train/unseen split with a loop in each region after {_MAX_SPLIT_TRIES} tries "
        f"(world {size_m} m, node_spacing_m={config.node_spacing_m}); use a larger world or a smaller spacing"
    )


def rasterize_trails(network: TrailNetwork, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest trail centreline and that trail's half-width, as uint8 rasters.

    Args:
        network: the trails.
        grid: the raster geometry (the cover grid).

    Returns:
        (dist, half_width): (H, W) uint8 each, in units of 0.05 m (`dist` saturates at 12.75 m).
    """
    ids = np.zeros(grid.shape, np.uint16)
    for e, line in enumerate(network.polylines):
        col, row = grid.to_px(line[:, 0], line[:, 1])
        pts = np.round(np.stack([col, row], axis=1) * 16).astype(np.int32)  # 4 fractional bits
        cv2.polylines(ids, [pts], False, int(e + 1), thickness=1, lineType=cv2.LINE_8, shift=4)
    dist_px, (near_r, near_c) = ndimage.distance_transform_edt(ids == 0, return_indices=True)
    dist = np.minimum(dist_px * (grid.res_m / DIST_UNIT_M), 255).astype(np.uint8)
    half = np.concatenate([[0.0], network.widths_m / 2.0])
    half_width = np.minimum(half[ids[near_r, near_c]] / DIST_UNIT_M, 255).astype(np.uint8)
    return dist, half_width
