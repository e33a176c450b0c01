"""Ground cover rasters (trails, bare soil, grass tone, forest, leaf litter) and the 3-D objects on them.

Both the aerial orthophoto (`aerial.py`) and the ground camera (`render.py`) colour the world from
these same rasters and objects, each with its own palette and light, so the two views share
structure (trail edges, tree, bush and rock layout) but not appearance.

Objects are primitives in world-local metres (see `raster`), z absolute (the terrain's datum):
crowns, bushes and rocks are axis-aligned ellipsoids, trunks vertical cylinders.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bevpf_core.data.world.presets import CoverConfig
from bevpf_core.data.world.raster import Grid, fractal_noise, sample_nearest
from bevpf_core.data.world.terrain import Heightfield
from bevpf_core.data.world.trails import DIST_UNIT_M, TrailNetwork, rasterize_trails

__all__ = [
    "KIND_BUSH",
    "KIND_CROWN",
    "KIND_ROCK",
    "CoverRasters",
    "Objects",
    "canopy_rasters",
    "make_cover",
    "make_objects",
]

KIND_CROWN = 0
KIND_BUSH = 1
KIND_ROCK = 2


@dataclass(frozen=True)
class CoverRasters:
    """Ground-cover fields on the cover grid (the orthophoto's grid), uint8 each.

    Attributes:
        grid: the raster geometry (`WorldConfig.aerial_res_m_per_px`).
        trail_dist: distance to the nearest trail centreline, units of `trails.DIST_UNIT_M`.
        trail_half_width: half-width of that trail, same units.
        soil: bare-soil weight, 0–255.
        tone: grass tone, 0 (lush) – 255 (dry).
        forest: forest weight, 0–255 (soft edges).
        litter: leaf-litter weight (under and near crowns), 0–255.
        canopy_top_m: (H_t, W_t) float32 crown-top height above the terrain on the terrain grid
            (0 where there is no crown); the ground camera draws distant forest with it.
    """

    grid: Grid
    trail_dist: np.ndarray
    trail_half_width: np.ndarray
    soil: np.ndarray
    tone: np.ndarray
    forest: np.ndarray
    litter: np.ndarray
    canopy_top_m: np.ndarray

    def trail_edge_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distance (m) from the nearest trail's edge at world-local points: < 0 on the trail."""
        d = sample_nearest(self.trail_dist, self.grid, x, y).astype(np.float32)
        h = sample_nearest(self.trail_half_width, self.grid, x, y).astype(np.float32)
        return (d - h) * DIST_UNIT_M


@dataclass(frozen=True)
class Objects:
    """Trees, bushes and rocks as primitives.

    Attributes:
        centre: (M, 3) float32 ellipsoid centres (x, y, z); the first `num_trees` are the crowns of the
            trees whose trunks follow.
        radii: (M, 3) float32 semi-axes along x, y, z.
        kind: (M,) uint8 `KIND_CROWN`, `KIND_BUSH` or `KIND_ROCK`.
        tint: (M,) float32 in [0, 1): per-object colour variation.
        trunk_base: (T, 3) float32 trunk foot points (on the terrain), T = `num_trees`.
        trunk_radius: (T,) float32.
        trunk_height: (T,) float32, foot to crown centre.
    """

    centre: np.ndarray
    radii: np.ndarray
    kind: np.ndarray
    tint: np.ndarray
    trunk_base: np.ndarray
    trunk_radius: np.ndarray
    trunk_height: np.ndarray

    @property
    def num_trees(self) -> int:
        return len(self.trunk_base)

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.kind == kind))


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def _forest_field(config: CoverConfig, grid: Grid, rng: np.random.Generator) -> np.ndarray:
    """Soft forest weight in [0, 1] covering `forest_frac` of the area (float32)."""
    if config.forest_frac <= 0:
        return np.zeros(grid.shape, np.float32)
    if config.forest_frac >= 1:
        return np.ones(grid.shape, np.float32)
    # Coarse field (4 m) upsampled: forest outlines need no finer detail than the crowns give them.
    coarse_res = 4.0
    coarse = Grid.covering((grid.width_px * grid.res_m, grid.height_m), coarse_res)
    noise = fractal_noise(coarse.shape, config.forest_scale_m / coarse_res, 4, 0.45, rng)
    threshold = np.quantile(noise, 1.0 - config.forest_frac)
    soft = _smoothstep(threshold - 0.12, threshold + 0.12, noise).astype(np.float32)
    return cv2.resize(soft, (grid.width_px, grid.height_px), interpolation=cv2.INTER_LINEAR)


def make_cover(
    config: CoverConfig, grid: Grid, trails: TrailNetwork, rng: np.random.Generator
) -> tuple[np.ndarray, ...]:
    """The trail, soil, tone and forest rasters (everything but litter and canopy, which need trees).

    Returns:
        (trail_dist, trail_half_width, soil, tone, forest) uint8 rasters on `grid`.
    """
    trail_dist, trail_half = rasterize_trails(trails, grid)
    forest = _forest_field(config, grid, rng)
    edge_m = (trail_dist.astype(np.float32) - trail_half) * DIST_UNIT_M
    patches = fractal_noise(grid.shape, 45.0 / grid.res_m, 5, 0.55, rng)
    # Worn ground along the trails, then a threshold giving `soil_frac` of open land.
    patches += 1.3 * np.exp(-np.maximum(edge_m, 0.0) / 1.5)
    open_land = forest < 0.5
    threshold = np.quantile(patches[open_land], 1.0 - config.soil_frac) if open_land.any() else 9.0
    soil = _smoothstep(threshold - 0.35, threshold + 0.35, patches) * (1.0 - forest)
    tone = 0.5 + 0.22 * fractal_noise(grid.shape, 70.0 / grid.res_m, 6, 0.5, rng)
    return trail_dist, trail_half, _to_u8(soil), _to_u8(tone), _to_u8(forest)


def _sample_uniform(count: int, size_m: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    return rng.random((count, 2)) * np.asarray(size_m)


def make_objects(
    config: CoverConfig,
    size_m: tuple[float, float],
    grid: Grid,
    terrain: Heightfield,
    trail_dist: np.ndarray,
    trail_half_width: np.ndarray,
    forest: np.ndarray,
    rng: np.random.Generator,
) -> Objects:
    """Trees (jittered grid thinned by the forest weight), bushes and rocks (thinned Poisson).

    Trunks keep `trunk_clearance_m` outside trail edges, bushes and rocks stay off the trails.
    """
    area_ha = size_m[0] * size_m[1] / 1e4

    def edge_at(xy: np.ndarray) -> np.ndarray:
        d = sample_nearest(trail_dist, grid, xy[:, 0], xy[:, 1]).astype(np.float32)
        h = sample_nearest(trail_half_width, grid, xy[:, 0], xy[:, 1]).astype(np.float32)
        return (d - h) * DIST_UNIT_M

    def forest_at(xy: np.ndarray) -> np.ndarray:
        return sample_nearest(forest, grid, xy[:, 0], xy[:, 1]).astype(np.float32) / 255.0

    # Trees: one candidate per cell of a jittered grid.
    s = config.tree_spacing_m
    gx, gy = np.meshgrid(np.arange(0.0, size_m[0], s), np.arange(0.0, size_m[1], s))
    cand = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.random((gx.size, 2)) * s
    cand = cand[(cand[:, 0] < size_m[0]) & (cand[:, 1] < size_m[1])]
    f = forest_at(cand)
    trunk_r = rng.uniform(*config.trunk_radius_m, len(cand))
    accept = rng.random(len(cand)) < np.maximum(f, config.open_tree_prob)
    accept &= edge_at(cand) > config.trunk_clearance_m + trunk_r
    tree_xy = cand[accept]
    trunk_r = trunk_r[accept]
    n_trees = len(tree_xy)
    crown_r = rng.uniform(*config.canopy_radius_m, n_trees)
    height = rng.uniform(*config.tree_height_m, n_trees)
    # Crown: an ovoid whose vertical semi-axis keeps its bottom at least 2.5 m above the ground.
    crown_rz = np.minimum(crown_r * rng.uniform(1.0, 1.6, n_trees), (height - 2.5) / 2.0)
    crown_h = height - crown_rz
    tree_z0 = terrain.height(tree_xy[:, 0], tree_xy[:, 1])

    # Bushes: more along forest edges and trail sides, fewer inside forest.
    lam_max = config.bush_density_per_ha * 3.5
    cand = _sample_uniform(rng.poisson(lam_max * area_ha), size_m, rng)
    f = forest_at(cand)
    e = edge_at(cand)
    bush_r = rng.uniform(*config.bush_radius_m, len(cand))
    intensity = config.bush_density_per_ha * (1.0 + 4.0 * f * (1.0 - f) + 1.2 * np.exp(-(((e - 1.8) / 1.5) ** 2)))
    intensity *= 1.0 - 0.6 * f
    accept = (rng.random(len(cand)) * lam_max < intensity) & (e > 0.3 + 0.6 * bush_r)
    bush_xy = cand[accept]
    bush_r = bush_r[accept]
    bush_rz = bush_r * rng.uniform(0.55, 0.9, len(bush_xy))
    bush_z0 = terrain.height(bush_xy[:, 0], bush_xy[:, 1])

    # Rocks: uniform, partly buried, off the trail surface.
    cand = _sample_uniform(rng.poisson(config.rock_density_per_ha * area_ha), size_m, rng)
    rock_r = rng.uniform(*config.rock_radius_m, len(cand))
    accept = edge_at(cand) > 0.2 + rock_r
    rock_xy = cand[accept]
    rock_r = rock_r[accept]
    n_rocks = len(rock_xy)
    rock_radii = np.stack(
        [rock_r, rock_r * rng.uniform(0.55, 1.0, n_rocks), rock_r * rng.uniform(0.4, 0.7, n_rocks)], axis=1
    )
    swap = rng.random(n_rocks) < 0.5  # long axis along x or y
    rock_radii[swap, :2] = rock_radii[swap, 1::-1]
    rock_z0 = terrain.height(rock_xy[:, 0], rock_xy[:, 1])

    centre = np.concatenate(
        [
            np.column_stack([tree_xy, tree_z0 + crown_h]),
            np.column_stack([bush_xy, bush_z0 + 0.7 * bush_rz]),
            np.column_stack([rock_xy, rock_z0 - 0.3 * rock_radii[:, 2]]),
        ]
    ).astype(np.float32)
    radii = np.concatenate(
        [np.column_stack([crown_r, crown_r, crown_rz]), np.column_stack([bush_r, bush_r, bush_rz]), rock_radii]
    ).astype(np.float32)
    kind = np.concatenate(
        [np.full(n_trees, KIND_CROWN), np.full(len(bush_xy), KIND_BUSH), np.full(n_rocks, KIND_ROCK)]
    ).astype(np.uint8)
    return Objects(
        centre=centre,
        radii=radii,
        kind=kind,
        tint=rng.random(len(kind)).astype(np.float32),
        trunk_base=np.column_stack([tree_xy, tree_z0]).astype(np.float32),
        trunk_radius=trunk_r.astype(np.float32),
        trunk_height=crown_h.astype(np.float32),
    )


def canopy_rasters(objects: Objects, grid: Grid, terrain: Heightfield) -> tuple[np.ndarray, np.ndarray]:
    """Leaf litter on the cover grid and the distant-forest canopy heightfield on the terrain grid.

    The canopy heightfield stands in for the crowns beyond the camera's object range: the crown
    tops, closed over 3 m and smoothed (a bumpy roof rather than one spire per tree), kept only
    where crowns cover most of the ground within about 10 m (stands of forest, not lone trees).

    Returns:
        (litter uint8 on `grid`, canopy_top_m float32 on `terrain.grid`, heights above the terrain).
    """
    crowns = objects.kind == KIND_CROWN
    centre = objects.centre[crowns]
    radii = objects.radii[crowns]
    cover = np.zeros(grid.shape, np.uint8)
    col, row = grid.to_px(centre[:, 0], centre[:, 1])
    for c, r, rad in zip(col, row, radii[:, 0] / grid.res_m, strict=True):
        cv2.circle(cover, (int(c), int(r)), int(rad * 1.15), 255, -1)
    litter = cv2.GaussianBlur(cover, (0, 0), 1.5 / grid.res_m)

    tgrid = terrain.grid
    top = centre[:, 2] + radii[:, 2] - objects.trunk_base[:, 2]
    canopy = np.zeros(tgrid.shape, np.float32)
    coverage = np.zeros(tgrid.shape, np.float32)
    col, row = tgrid.to_px(centre[:, 0], centre[:, 1])
    for i in np.argsort(top):
        radius = max(1, int(radii[i, 0] / tgrid.res_m))
        cv2.circle(canopy, (int(col[i]), int(row[i])), radius, float(top[i] - 0.25 * radii[i, 2]), -1)
        cv2.circle(coverage, (int(col[i]), int(row[i])), radius, 1.0, -1)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(1.5 / tgrid.res_m) + 1,) * 2)
    canopy = cv2.morphologyEx(canopy, cv2.MORPH_CLOSE, kernel)
    canopy = cv2.GaussianBlur(canopy, (0, 0), 1.5 / tgrid.res_m)
    density = cv2.GaussianBlur(coverage, (0, 0), 6.0 / tgrid.res_m)
    canopy *= _smoothstep(0.45, 0.7, density)
    return litter, canopy.astype(np.float32)
