"""The aerial orthophoto: the world seen straight down, crowns hiding what is under them, with shadows.

The image lies on the cover grid (north-up, `WorldConfig.aerial_res_m_per_px`) and uses the aerial
`AppearanceConfig` (season, sun), which may differ from the ground recording's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bevpf_core.data.world.cover import KIND_BUSH, KIND_CROWN, KIND_ROCK
from bevpf_core.data.world.palette import PALETTES, Sun, to_srgb_u8
from bevpf_core.data.world.raster import Grid, stream_rng
from bevpf_core.data.world.scene import World
from bevpf_core.data.world.shading import Textures, ground_albedo
from bevpf_core.data.world.trails import DIST_UNIT_M

__all__ = ["KIND_GROUND", "Orthophoto", "TopView", "cast_shadows", "render_orthophoto", "splat_objects"]

KIND_GROUND = -1
_CHUNK_ROWS = 512


@dataclass(frozen=True)
class TopView:
    """The objects seen from straight above, on the cover grid.

    Attributes:
        terrain_m: (H, W) float32 terrain height.
        top_m: (H, W) float32 height of the uppermost object surface above the terrain (0: ground).
        bottom_m: (H, W) float32 height of that object's lower surface above the terrain (inf: none).
        kind: (H, W) int8 object kind seen (`KIND_GROUND` for bare ground).
        tint: (H, W) float16 per-object tint.
        normal: (H, W, 3) float16 unit normal of the surface seen (ground pixels: (0, 0, 1)).
    """

    terrain_m: np.ndarray
    top_m: np.ndarray
    bottom_m: np.ndarray
    kind: np.ndarray
    tint: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True)
class Orthophoto:
    """The rendered orthophoto.

    Attributes:
        image: (H, W, 3) uint8 RGB, north-up, on the cover grid.
        canopy: (H, W) bool, pixels where a tree crown hides the ground.
    """

    image: np.ndarray
    canopy: np.ndarray


def splat_objects(world: World, textures: Textures) -> TopView:
    """Rasterise crowns, bushes and rocks seen from above (the highest surface wins)."""
    grid = world.cover.grid
    tz = world.terrain
    terrain = cv2.resize(tz.z_m, (grid.width_px, grid.height_px), interpolation=cv2.INTER_LINEAR)
    surface = terrain.copy()  # absolute height of what is seen
    bottom = np.full(grid.shape, np.inf, np.float32)
    kind = np.full(grid.shape, KIND_GROUND, np.int8)
    tint = np.zeros(grid.shape, np.float16)
    normal = np.zeros((*grid.shape, 3), np.float16)
    normal[..., 2] = 1.0
    xs, ys = grid.centres()
    obj = world.objects
    col, row = grid.to_px(obj.centre[:, 0], obj.centre[:, 1])
    reach = obj.radii[:, :2].max(axis=1) / grid.res_m + 1.0
    c0 = np.clip(np.floor(col - reach), 0, grid.width_px).astype(int)
    c1 = np.clip(np.ceil(col + reach), 0, grid.width_px).astype(int)
    r0 = np.clip(np.floor(row - reach), 0, grid.height_px).astype(int)
    r1 = np.clip(np.ceil(row + reach), 0, grid.height_px).astype(int)
    for i in range(len(obj.kind)):
        if c0[i] >= c1[i] or r0[i] >= r1[i]:
            continue
        cx, cy, cz = obj.centre[i]
        rx, ry, rz = obj.radii[i]
        wx = xs[c0[i] : c1[i]]
        wy = ys[r0[i] : r1[i]]
        dx = (wx - cx) / rx
        dy = (wy - cy) / ry
        rho2 = dy[:, None] ** 2 + dx[None, :] ** 2
        if obj.kind[i] == KIND_ROCK:
            limit = 1.0
        else:  # leafy: a ragged outline from the shared leaf noise
            limit = np.clip(0.9 - 0.12 * textures.leaf.grid(wx + 31.0 * i, wy), 0.45, 1.0)
        inside = rho2 < limit
        h = np.sqrt(np.maximum(1.0 - rho2, 0.0))
        top = cz + rz * h
        win = (slice(r0[i], r1[i]), slice(c0[i], c1[i]))
        write = inside & (top > surface[win])
        if not write.any():
            continue
        surface[win][write] = top[write]
        bottom[win][write] = (cz - rz * h - terrain[win])[write]
        kind[win][write] = obj.kind[i]
        tint[win][write] = obj.tint[i]
        n = np.stack(np.broadcast_arrays(dx[None, :] / rx, dy[:, None] / ry, h / rz), axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        normal[win][write] = n[write]
    top_m = np.maximum(surface - terrain, 0.0).astype(np.float32)
    bottom = np.maximum(bottom, 0.0)
    # Trunks: the occluder under a crown reaches down to the ground there (they show in low sun).
    tcol, trow = grid.to_px(obj.trunk_base[:, 0], obj.trunk_base[:, 1])
    tc = np.clip(tcol.astype(int), 0, grid.width_px - 1)
    tr = np.clip(trow.astype(int), 0, grid.height_px - 1)
    bottom[tr, tc] = np.where(top_m[tr, tc] > 0, 0.0, bottom[tr, tc])
    return TopView(terrain, top_m, bottom, kind, tint, normal)


def _pool(a: np.ndarray, factor: int, op) -> np.ndarray:
    h, w = (a.shape[0] // factor) * factor, (a.shape[1] // factor) * factor
    return op(op(a[:h, :w].reshape(h // factor, factor, w // factor, factor), axis=3), axis=1)


def cast_shadows(
    top_m: np.ndarray,
    bottom_m: np.ndarray,
    receiver_m: np.ndarray | None,
    grid: Grid,
    sun: Sun,
    factor: int = 2,
) -> np.ndarray:
    """Sunlit share of each pixel: 1 in sun, 0 in the shadow of an object, soft at the edges.

    A point at height `receiver` above the terrain is in shadow when the ray towards the sun passes,
    at some horizontal distance t, between the `bottom` and `top` of an occluder: bottom < receiver +
    t·tan(elevation) < top (the terrain's own relief casts no shadows: it is gentle). Computed at
    `factor` times coarser resolution and smoothed back up.

    Args:
        top_m, bottom_m: (H, W) occluder extents above the terrain (see `TopView`).
        receiver_m: (H, W) receiving surface height above the terrain; None: the ground (0).
        grid: the rasters' geometry.
        sun: the light.
        factor: coarsening factor (integer ≥ 1).

    Returns:
        (H, W) float32 in [0, 1].
    """
    top = _pool(top_m, factor, np.max)
    bottom = _pool(bottom_m, factor, np.min)
    receiver = None if receiver_m is None else _pool(receiver_m, factor, np.min)
    res = grid.res_m * factor
    horizontal = float(np.hypot(sun.direction[0], sun.direction[1]))
    shadow = np.zeros(top.shape, bool)
    if horizontal > 1e-6 and top.max() > 0:
        ux, uy = sun.direction[0] / horizontal, sun.direction[1] / horizontal
        rise_per_step = res * sun.direction[2] / horizontal
        steps = int(np.ceil(float(top.max()) / rise_per_step)) + 1
        height, width = top.shape
        for k in range(1, steps + 1):
            dc = int(round(k * ux))
            dr = int(round(-k * uy))  # rows run south
            if abs(dc) >= width or abs(dr) >= height:
                break
            # receiver pixel p = (r, c) looks at occluder q = (r + dr, c + dc)
            rp = slice(max(0, -dr), height - max(0, dr))
            cp = slice(max(0, -dc), width - max(0, dc))
            rq = slice(max(0, dr), height - max(0, -dr))
            cq = slice(max(0, dc), width - max(0, -dc))
            ray = k * rise_per_step if receiver is None else receiver[rp, cp] + k * rise_per_step
            shadow[rp, cp] |= (bottom[rq, cq] < ray) & (ray < top[rq, cq])
    lit = cv2.GaussianBlur((~shadow).astype(np.float32), (0, 0), 0.7)
    lit = cv2.resize(lit, (top.shape[1] * factor, top.shape[0] * factor), interpolation=cv2.INTER_LINEAR)
    out = np.ones(top_m.shape, np.float32)
    out[: lit.shape[0], : lit.shape[1]] = lit
    return out


def render_orthophoto(world: World, textures: Textures, top_view: TopView | None = None) -> Orthophoto:
    """Render the orthophoto of `world` with its aerial appearance.

    Args:
        world: the world.
        textures: its noise tiles (`shading.make_textures(world.seed)`).
        top_view: `splat_objects(world, textures)` if already computed.

    Returns:
        The image and the canopy mask.
    """
    config = world.config.aerial
    palette = PALETTES[config.season]
    sun = Sun.of(config)
    grid = world.cover.grid
    view = splat_objects(world, textures) if top_view is None else top_view
    lit = cast_shadows(view.top_m, view.bottom_m, view.top_m, grid, sun)
    terrain_normals = world.terrain.normals()
    xs, ys = grid.centres()
    cover = world.cover
    rng = stream_rng(world.seed, "aerial/noise")
    out = np.empty((*grid.shape, 3), np.uint8)
    for r0 in range(0, grid.height_px, _CHUNK_ROWS):
        rows = slice(r0, min(grid.height_px, r0 + _CHUNK_ROWS))
        y = ys[rows]
        X, Y = np.meshgrid(xs, y)
        fine = textures.aerial_fine.grid(xs, y)
        albedo = ground_albedo(
            palette,
            cover.trail_dist[rows].astype(np.float32) * DIST_UNIT_M,
            cover.trail_half_width[rows].astype(np.float32) * DIST_UNIT_M,
            cover.soil[rows].astype(np.float32) / 255.0,
            cover.tone[rows].astype(np.float32) / 255.0,
            cover.litter[rows].astype(np.float32) / 255.0,
            textures.edge.grid(xs, y),
            0.10 * fine + 0.06 * textures.ground_coarse.grid(xs, y),
            0.05 * fine,
        )
        kind = view.kind[rows]
        tint = view.tint[rows].astype(np.float32)
        leaf = textures.leaf.grid(xs * 1.7, y * 1.7)
        crown = kind == KIND_CROWN
        albedo[crown] = palette.crown_colour(tint[crown]) * (0.85 + 0.22 * leaf[crown])[:, None]
        bush = kind == KIND_BUSH
        albedo[bush] = palette.bush * (0.8 + 0.4 * tint[bush] + 0.2 * leaf[bush])[:, None]
        rock = kind == KIND_ROCK
        albedo[rock] = palette.rock * (0.85 + 0.3 * tint[rock] + 0.08 * fine[rock])[:, None]
        # Normals: objects' own where seen, else the terrain's (on the terrain grid, nearest).
        normal = view.normal[rows].astype(np.float32)
        ground = kind == KIND_GROUND
        tr = np.clip(
            ((world.size_m[1] - Y) / world.terrain.grid.res_m).astype(int), 0, world.terrain.grid.height_px - 1
        )
        tc = np.clip((X / world.terrain.grid.res_m).astype(int), 0, world.terrain.grid.width_px - 1)
        normal[ground] = terrain_normals[tr[ground], tc[ground]]
        sky = np.where(ground, 1.0 - 0.35 * cover.litter[rows].astype(np.float32) / 255.0, 0.75 + 0.25 * normal[..., 2])
        light = sun.light(normal @ sun.direction, lit[rows], sky)
        colour = albedo * light[..., None]
        out[rows] = to_srgb_u8(colour)
    out = cv2.GaussianBlur(out, (0, 0), 0.6)
    if config.noise_std > 0:
        noisy = out.astype(np.float32) + rng.normal(0.0, config.noise_std, out.shape).astype(np.float32)
        out = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
    return Orthophoto(image=out, canopy=view.kind == KIND_CROWN)
