"""The onboard RGB-D camera: ray casting of the terrain heightfield and of the objects near the robot.

Per pixel a ray leaves the camera; the terrain hit is found by marching the ray in geometrically
growing steps and refining the first crossing (regula falsi). Crowns, bushes and rocks (ellipsoids)
and trunks (vertical cylinders) within `CameraConfig.object_range_m` are intersected exactly, each
over the pixels of its projected bounding box, with a z-buffer; farther forest is drawn as a canopy
heightfield over the terrain. Colours come from the same cover rasters the aerial uses, with the
ground recording's palette and sun, plus procedural detail faded with the pixel footprint.

Depth is the z-depth in the optical frame (the distance along the optical axis), 0 where nothing
is hit within `CameraConfig.max_depth_m` (sky, far terrain).

Convention: `T_robot_camera` maps optical-frame points (z forward, x right, y down) into the robot
frame (x forward, y left, z up); the robot frame's origin is on the ground under the robot, and the
robot's pitch and roll follow the terrain slope (the SE(2) pose is its projection on the ground).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevpf_core.data.world.cover import KIND_BUSH, KIND_CROWN, KIND_ROCK
from bevpf_core.data.world.palette import PALETTES, Palette, Sun, to_linear, to_srgb_u8
from bevpf_core.data.world.presets import CameraConfig
from bevpf_core.data.world.raster import sample_bilinear, sample_nearest
from bevpf_core.data.world.scene import World
from bevpf_core.data.world.shading import Textures, ground_albedo
from bevpf_core.data.world.trails import DIST_UNIT_M

__all__ = [
    "Camera",
    "GroundRenderer",
    "attitude_on_slope",
    "coarse_fine_grid",
    "first_crossing",
    "robot_attitude",
    "single_threaded",
]

_NEAR_M = 0.05
_MARCH_T0_M = 0.4
_MARCH_T1_M = 600.0
_MARCH_STEPS = 22
_REFINE_STEPS = 4
_BRACKET_REFINE_STEPS = 3
_BRACKET_MAX_RATIO = 1.3  # neighbours' hits farther apart than this (a silhouette): march in full
_FOG_M = 3000.0
_SKY_ZENITH = to_linear((0.36, 0.55, 0.84))
_SKY_HORIZON = to_linear((0.78, 0.84, 0.90))
_HAZE = to_linear((0.74, 0.80, 0.86))
_ID_TERRAIN = -1
_ID_SKY = -2
_ID_FAR_CANOPY = -3
# The 12 edges of a box whose 8 corners are numbered i·4 + j·2 + k for (x, y, z) bounds (i, j, k).
_BOX_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run torch single-threaded inside the block (restoring the thread count after).

    The renderer's torch work is many small ops; on a 2-core machine a second intra-op thread only
    adds contention (measured 5–10× slower while another process is busy), and the generator
    parallelises over routes with processes instead.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def coarse_fine_grid(height_px: int, width_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixel layout of coarse-to-fine ray marching: pixels (2i, 2j) are marched in full, every
    other pixel brackets its hit between those of its four coarse neighbours.

    Returns:
        coarse_index: (hc, wc) int64 flat indices of the coarse pixels, hc = ⌈H/2⌉, wc = ⌈W/2⌉.
        nb_rows, nb_cols: (H, W, 4) coarse-grid rows / columns of each pixel's four coarse neighbours.
        is_coarse: (H·W,) bool, the pixel is a coarse one.
    """
    rows, cols = np.arange(height_px), np.arange(width_px)
    hc, wc = (height_px + 1) // 2, (width_px + 1) // 2
    coarse_index = (rows[::2, None] * width_px + cols[None, ::2]).astype(np.int64)
    r0, c0 = rows // 2, cols // 2
    r1, c1 = np.minimum(r0 + rows % 2, hc - 1), np.minimum(c0 + cols % 2, wc - 1)
    nb_rows = np.stack(np.broadcast_arrays(r0[:, None], r0[:, None], r1[:, None], r1[:, None]), -1)
    nb_cols = np.stack(np.broadcast_arrays(c0[None, :], c1[None, :], c0[None, :], c1[None, :]), -1)
    is_coarse = ((rows[:, None] % 2 == 0) & (cols[None, :] % 2 == 0)).reshape(-1)
    return coarse_index, nb_rows, nb_cols, is_coarse


@dataclass(frozen=True)
class Camera:
    """A pinhole camera mounted on the robot.

    Attributes:
        width_px, height_px: image size.
        K: (3, 3) float64 intrinsics (pixel centres at integer coordinates).
        T_robot_camera: (4, 4) float64 extrinsic (optical frame → robot frame).
        max_depth_m: depth beyond this is 0 (invalid).
        object_range_m: objects beyond this horizontal range are not drawn as 3-D primitives.
    """

    width_px: int
    height_px: int
    K: np.ndarray
    T_robot_camera: np.ndarray
    max_depth_m: float
    object_range_m: float

    @staticmethod
    def of(config: CameraConfig, width_px: int | None = None, height_px: int | None = None) -> Camera:
        """The camera of `config` (optionally at another image size with the same field of view)."""
        w = config.width_px if width_px is None else width_px
        h = config.height_px if height_px is None else height_px
        f = (w / 2.0) / np.tan(np.radians(config.hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        p = np.radians(config.pitch_deg)
        z_c = np.array([np.cos(p), 0.0, -np.sin(p)])  # optical axis, pitched down
        x_c = np.array([0.0, -1.0, 0.0])  # image right = robot right
        y_c = np.cross(z_c, x_c)  # image down
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x_c, y_c, z_c])
        T[:3, 3] = [config.forward_m, 0.0, config.height_m]
        return Camera(w, h, K, T, float(config.max_depth_m), float(config.object_range_m))


def first_crossing(
    gap: Callable[[Tensor, Tensor], Tensor], d: Tensor, ts: Tensor, g: Tensor, refine_steps: int, above_first: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """The first crossing of a surface along each ray, from samples of its gap, refined by regula falsi.

    Shared by the world's and the drape's ray marchers: a bracket between the last sample above the
    surface and the first at or below it (or the ray's start, above it), then `refine_steps` of regula
    falsi with the step kept in [5 %, 95 %] of the bracket so that it always shrinks.

    Args:
        gap: `gap(d_rays, t)` → height of the ray above the surface at depths `t` (S, K) for the rays
            `d_rays` (S, 3); > 0 above.
        d: (M, 3) ray directions. ts: (M, K) increasing samples of t. g: (M, K) `gap` at them.
        refine_steps: regula-falsi iterations.
        above_first: the first sample must be above the surface (a bracket from a guess); if False,
            the ray's start counts as above it.

    Returns:
        found (M,) bool (a crossing was bracketed), the indices (S,) of those rays, and t (S, 1) float32
        of their crossings.
    """
    below = g <= 0.0
    k = torch.argmax(below.to(torch.uint8), dim=1)
    found = below.any(dim=1) & ((k > 0) if above_first else torch.ones_like(k, dtype=torch.bool))
    sel = torch.nonzero(found)[:, 0]
    if sel.numel() == 0:
        return found, sel, torch.empty(0, 1, dtype=ts.dtype)
    k = k[sel]
    first = (k == 0)[:, None]
    km1 = torch.clamp(k - 1, min=0)
    t_hi = ts[sel, k][:, None]
    g_hi = g[sel, k][:, None]
    t_lo = torch.where(first, torch.zeros_like(t_hi), ts[sel, km1][:, None])
    g_lo = torch.where(first, torch.ones_like(g_hi), g[sel, km1][:, None])
    ds = d[sel]
    for _ in range(refine_steps):
        t_mid = t_lo + (t_hi - t_lo) * torch.clamp(g_lo / torch.clamp(g_lo - g_hi, min=1e-6), 0.05, 0.95)
        g_mid = gap(ds, t_mid)
        above = g_mid > 0
        t_lo = torch.where(above, t_mid, t_lo)
        g_lo = torch.where(above, g_mid, g_lo)
        t_hi = torch.where(above, t_hi, t_mid)
        g_hi = torch.where(above, g_hi, g_mid)
    return found, sel, t_lo + (t_hi - t_lo) * torch.clamp(g_lo / torch.clamp(g_lo - g_hi, min=1e-6), 0.0, 1.0)


def robot_attitude(world: World, pose_local: np.ndarray) -> np.ndarray:
    """T_world_robot (4, 4) float64 of a robot at SE(2) pose (x, y, θ) standing on the terrain.

    The robot's origin is on the terrain; its x axis climbs the slope along its heading and its
    y axis the slope across it (slopes from the heightfield over ±1 m, i.e. a ~2 m wheelbase).
    """
    x, y, yaw = (float(v) for v in pose_local)
    z = float(world.terrain.height(np.array(x), np.array(y)))
    gx, gy = world.terrain.gradient(np.array(x), np.array(y), step_m=1.0)
    return attitude_on_slope(x, y, z, yaw, float(gx), float(gy))


def attitude_on_slope(x: float, y: float, z: float, yaw_rad: float, dz_dx: float, dz_dy: float) -> np.ndarray:
    """T_world_robot (4, 4) float64 of a robot at (x, y) with heading `yaw_rad`, standing at height z on
    ground of gradient (dz/dx, dz/dy): its x axis climbs the slope along its heading, y across it."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    forward = np.array([c, s, c * dz_dx + s * dz_dy])
    left = np.array([-s, c, -s * dz_dx + c * dz_dy])
    forward /= np.linalg.norm(forward)
    up = np.cross(forward, left)
    up /= np.linalg.norm(up)
    left = np.cross(up, forward)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([forward, left, up])
    T[:3, 3] = [x, y, z]
    return T


class GroundRenderer:
    """Renders RGB-D frames of one world from robot poses (state: the camera rays and the world).

    Args:
        world: the world.
        textures: its noise tiles.
        ground_lit: (H, W) float32 or uint8 (255 = 1) sunlit share of the ground on the cover grid
            for the ground recording's sun (`aerial.cast_shadows` with the ground's `Sun`).
        camera: the camera (default `Camera.of(world.config.camera)`).
    """

    def __init__(self, world: World, textures: Textures, ground_lit: np.ndarray, camera: Camera | None = None) -> None:
        self.world = world
        self.textures = textures
        self.camera = Camera.of(world.config.camera) if camera is None else camera
        appearance = world.config.ground
        self.palette: Palette = PALETTES[appearance.season]
        self.sun = Sun.of(appearance)
        self.noise_std = float(appearance.noise_std)
        if ground_lit.shape != world.cover.grid.shape:
            raise ValueError(f"ground_lit has shape {ground_lit.shape}, the cover grid {world.cover.grid.shape}")
        self._lit = ground_lit
        self._lit_scale = 1.0 / 255.0 if ground_lit.dtype == np.uint8 else 1.0
        cam = self.camera
        u, v = np.meshgrid(np.arange(cam.width_px, dtype=np.float64), np.arange(cam.height_px, dtype=np.float64))
        K = cam.K
        x_n = (u - K[0, 2]) / K[0, 0]
        y_n = (v - K[1, 2]) / K[1, 1]
        self._rays_cam = np.stack([x_n, y_n, np.ones_like(x_n)], axis=-1).astype(np.float32)  # (H, W, 3), z = 1
        self._pixel_angle = float(1.0 / K[0, 0])  # radians per pixel at the centre
        obj = world.objects
        self._ell_centre = obj.centre.astype(np.float32)
        self._ell_radii = obj.radii.astype(np.float32)
        self._ell_inv_radii = (1.0 / obj.radii).astype(np.float32)
        self._trunk_base = obj.trunk_base.astype(np.float32)
        self._trunk_r = obj.trunk_radius.astype(np.float32)
        self._trunk_h = obj.trunk_height.astype(np.float32)
        self._n_ell = len(obj.kind)
        self._z_ceiling = float(world.terrain.z_m.max() + world.cover.canopy_top_m.max() + 1.0)
        z = world.terrain.z_m
        self._surface = torch.from_numpy(np.stack([z, z + world.cover.canopy_top_m]).astype(np.float32))[None]
        self._march_ts = _MARCH_T0_M * (_MARCH_T1_M / _MARCH_T0_M) ** (torch.arange(_MARCH_STEPS) / (_MARCH_STEPS - 1))
        # Coarse-to-fine marching: pixels (2i, 2j) are marched in full, the others bracket their hit
        # between those of their four coarse neighbours.
        self._coarse_index, self._nb_rows, self._nb_cols, self._is_coarse = coarse_fine_grid(cam.height_px, cam.width_px)
        vignette = 1.0 - 0.25 * (x_n**2 + y_n**2) / max(1e-6, float((x_n**2 + y_n**2).max()))
        self._vignette = vignette.astype(np.float32)

    # ------------------------------------------------------------------------------------ geometry

    def camera_pose(self, pose_local: np.ndarray) -> np.ndarray:
        """T_world_camera (4, 4) float64 for a robot at world-local SE(2) pose (x, y, θ)."""
        return robot_attitude(self.world, pose_local) @ self.camera.T_robot_camera

    def _gap(self, o: np.ndarray, d: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Height of rays o + t·d above the surface, and the canopy height counted there.

        The surface is the terrain within `object_range_m` of the camera (horizontally) and the
        terrain plus the canopy heightfield beyond. Samples use torch's `grid_sample` (bilinear),
        several times faster than numpy gathers.

        Args:
            o: (3,) ray origin. d: (M, 3) directions with unit z-depth. t: (M, K) ray parameters.

        Returns:
            (gap (M, K), canopy height (M, K), 0 within the object range).
        """
        sx, sy = 2.0 / self.world.size_m[0], 2.0 / self.world.size_m[1]
        ox, oy, oz = (float(v) for v in o)
        dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        grid = torch.stack([(ox + t * dx) * sx - 1.0, 1.0 - (oy + t * dy) * sy], dim=-1)
        h = F.grid_sample(self._surface, grid[None], mode="bilinear", padding_mode="border", align_corners=False)[0]
        beyond = t * torch.sqrt(dx * dx + dy * dy) > self.camera.object_range_m
        return oz + t * dz - torch.where(beyond, h[1], h[0]), (h[1] - h[0]) * beyond

    def _march(
        self, o: np.ndarray, d: np.ndarray, ts: Tensor, refine_steps: int, above_first: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First crossing of the surface among the samples `ts` of each ray, refined by regula falsi.

        Args:
            o: (3,) origin. d: (M, 3) directions. ts: (K,) or (M, K) increasing samples of t.
            refine_steps: regula-falsi iterations in the bracketing interval.
            above_first: the first sample must be above the surface (a bracket from a guess); if
                False, the ray's origin is taken as above it (the camera is).

        Returns:
            t (M,) float32 (inf where no crossing), far (M,) bool (hit on the distant canopy),
            found (M,) bool (a crossing was bracketed).
        """
        m = len(d)
        dt = torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32))
        ts = ts.expand(m, -1) if ts.ndim == 1 else ts
        g, _ = self._gap(o, dt, ts)
        found, sel, t_final = first_crossing(lambda rays, t: self._gap(o, rays, t)[0], dt, ts, g, refine_steps,
                                             above_first)
        t_out = np.full(m, np.inf, np.float32)
        far = np.zeros(m, bool)
        if sel.numel() == 0:
            return t_out, far, found.numpy()
        ds = dt[sel]
        _, canopy_h = self._gap(o, ds, t_final)
        idx = sel.numpy()
        t_out[idx] = t_final[:, 0].numpy()
        far[idx] = (canopy_h[:, 0] > 0.5).numpy()
        return t_out, far, found.numpy()

    def _march_terrain(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z-depth t of the first terrain (or far-canopy) hit of rays o + t·d, inf where none.

        Args:
            o: (3,) ray origin. d: (N, 3) directions with unit z-depth.

        Returns:
            (t (N,) float32, far_canopy (N,) bool: the hit is on the distant canopy heightfield).
        """
        n = len(d)
        t_hit = np.full(n, np.inf, np.float32)
        far = np.zeros(n, bool)
        # A ray that stays above the highest surface over the whole march cannot hit anything.
        lowest = o[2] + np.minimum(_MARCH_T0_M * d[:, 2], _MARCH_T1_M * d[:, 2])
        active = np.flatnonzero(lowest < self._z_ceiling)
        if active.size:
            t_hit[active], far[active], _ = self._march(o, d[active], self._march_ts, _REFINE_STEPS, False)
        return t_hit, far

    def _march_image(self, o: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_march_terrain` for an image (H, W, 3) of rays, coarse to fine.

        Every other row and column is marched in full; each other pixel brackets its hit between
        the hits of its (up to) four coarse neighbours (±15 %) and refines it, or is marched in full
        where their hits differ by more than 30 % or the bracket fails (silhouettes of hills, the sky
        line). A pixel whose coarse neighbours all see the sky is sky. Against a 6000-step march this
        leaves about 0.1 % of the pixels within the depth range more than 1 % off (at hill crests).

        Returns:
            (t (H·W,), far (H·W,)) as `_march_terrain`.
        """
        h, w = rays.shape[:2]
        flat = rays.reshape(-1, 3)
        t = np.full(h * w, np.inf, np.float32)
        far = np.zeros(h * w, bool)
        coarse = self._coarse_index
        t_c, far_c = self._march_terrain(o, flat[coarse.ravel()])
        t_c = t_c.reshape(coarse.shape)
        far_c = far_c.reshape(coarse.shape)
        t[coarse.ravel()] = t_c.ravel()
        far[coarse.ravel()] = far_c.ravel()
        # The four coarse neighbours of every pixel: (H, W, 4).
        nb_t = t_c[self._nb_rows, self._nb_cols].reshape(-1, 4)
        nb_far = far_c[self._nb_rows, self._nb_cols].reshape(-1, 4)
        rest = ~self._is_coarse
        all_sky = np.isinf(nb_t).all(axis=-1)
        with np.errstate(invalid="ignore"):  # inf / inf where all neighbours see the sky
            smooth = nb_t.max(axis=-1) <= _BRACKET_MAX_RATIO * nb_t.min(axis=-1)
        bracket = rest & np.isfinite(nb_t).all(axis=-1) & ~nb_far.any(axis=-1) & smooth
        full = rest & ~all_sky & ~bracket
        idx = np.flatnonzero(bracket)
        if idx.size:
            lo = nb_t[idx].min(axis=1) * 0.85
            hi = nb_t[idx].max(axis=1) * 1.15
            ts = torch.from_numpy(np.stack([lo, hi], axis=1).astype(np.float32))
            t_b, far_b, found = self._march(o, flat[idx], ts, _BRACKET_REFINE_STEPS, True)
            t[idx[found]] = t_b[found]
            far[idx[found]] = far_b[found]
            full[idx[~found]] = True
        idx = np.flatnonzero(full)
        if idx.size:
            t[idx], far[idx] = self._march_terrain(o, flat[idx])
        return t, far

    def _visible_objects(self, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Primitives near enough and in view, with their pixel bounding boxes.

        Returns:
            (ids (P,) int: ellipsoid index, or n_ellipsoids + trunk index; boxes (P, 4) int
            (r0, r1, c0, c1); nearest z-depth of each box (P,) float32).
        """
        cam = self.camera
        o = T_world_camera[:3, 3]
        R_cw = T_world_camera[:3, :3].T
        # Axis-aligned bounds (P, 3) of the ellipsoids, then of the trunks.
        lo = np.concatenate([self._ell_centre - self._ell_radii, self._trunk_base])
        lo[self._n_ell :, :2] -= self._trunk_r[:, None]
        hi = np.concatenate([self._ell_centre + self._ell_radii, self._trunk_base])
        hi[self._n_ell :, :2] += self._trunk_r[:, None]
        hi[self._n_ell :, 2] += self._trunk_h
        centre_xy = (lo[:, :2] + hi[:, :2]) / 2.0
        near = np.sum((centre_xy - o[:2]) ** 2, axis=1) < cam.object_range_m**2
        ids = np.flatnonzero(near)
        lo, hi = lo[ids], hi[ids]
        # The 8 corners of each axis-aligned box, in the camera frame: (P, 8, 3).
        corners = np.stack(
            [
                np.stack([(lo, hi)[i][:, 0], (lo, hi)[j][:, 1], (lo, hi)[k][:, 2]], axis=1)
                for i in (0, 1)
                for j in (0, 1)
                for k in (0, 1)
            ],
            axis=1,
        )
        pc = (corners - o) @ R_cw.T
        z = pc[..., 2]
        # Clip each box to the half-space in front of the near plane: its outline there is spanned by
        # the corners in front and the points where its 12 edges cross the plane.
        ea, eb = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
        za, zb = z[:, ea], z[:, eb]
        crossing = (za - _NEAR_M) * (zb - _NEAR_M) < 0
        s_cross = np.where(crossing, (_NEAR_M - za) / np.where(crossing, zb - za, 1.0), 0.0)
        cut = pc[:, ea] + s_cross[..., None] * (pc[:, eb] - pc[:, ea])  # (P, 12, 3)
        pts = np.concatenate([pc, cut], axis=1)
        valid = np.concatenate([z >= _NEAR_M, crossing], axis=1)
        zp = np.maximum(pts[..., 2], _NEAR_M)
        u = cam.K[0, 2] + cam.K[0, 0] * pts[..., 0] / zp
        v = cam.K[1, 2] + cam.K[1, 1] * pts[..., 1] / zp
        big = 1e9
        c0 = np.floor(np.clip(np.where(valid, u, big).min(axis=1), -1, cam.width_px + 1)).astype(int)
        c1 = np.ceil(np.clip(np.where(valid, u, -big).max(axis=1), -1, cam.width_px + 1)).astype(int) + 1
        r0 = np.floor(np.clip(np.where(valid, v, big).min(axis=1), -1, cam.height_px + 1)).astype(int)
        r1 = np.ceil(np.clip(np.where(valid, v, -big).max(axis=1), -1, cam.height_px + 1)).astype(int) + 1
        c0 = np.clip(c0, 0, cam.width_px)
        c1 = np.clip(c1, 0, cam.width_px)
        r0 = np.clip(r0, 0, cam.height_px)
        r1 = np.clip(r1, 0, cam.height_px)
        keep = valid.any(axis=1) & (c1 > c0) & (r1 > r0)
        boxes = np.stack([r0, r1, c0, c1], axis=1)[keep]
        return ids[keep], boxes, np.maximum(z.min(axis=1), _NEAR_M)[keep].astype(np.float32)

    def _intersect_objects(
        self, o: np.ndarray, rays: np.ndarray, zbuf: np.ndarray, idbuf: np.ndarray, T_world_camera: np.ndarray
    ) -> None:
        """Ray-cast the visible primitives into the z-buffer `zbuf` / `idbuf` (H, W), in place."""
        ids, boxes, znear = self._visible_objects(T_world_camera)
        leaf = self.textures.leaf
        order = np.argsort(znear)  # front to back: boxes already hidden are skipped quickly
        for j in order:
            i = int(ids[j])
            r0, r1, c0, c1 = (int(b) for b in boxes[j])
            zb = zbuf[r0:r1, c0:c1]
            if znear[j] >= zb.max():
                continue
            d = rays[r0:r1, c0:c1]
            if i < self._n_ell:
                inv = self._ell_inv_radii[i]
                oc = (o - self._ell_centre[i]) * inv  # origin in the unit-sphere space
                dd = d * inv
                a = np.einsum("ijk,ijk->ij", dd, dd)
                b = dd @ oc
                c = float(oc @ oc) - 1.0
                rho2 = (c + 1.0) - b * b / a  # squared closest approach, unit-sphere space
                disc = b * b - a * c
                ok = disc > 0
                if not ok.any():
                    continue
                t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
                kind = self.world.objects.kind[i]
                if kind != KIND_ROCK:
                    # Leafy outline: near the silhouette, reject rays where the leaf noise is low.
                    tc = -b / a
                    px = o[0] + tc * d[..., 0]
                    py = o[1] + tc * d[..., 1]
                    pz = o[2] + tc * d[..., 2]
                    noise = leaf.at(px + py + 31.0 * i, pz * 1.3)
                    ok &= rho2 < np.clip(0.9 - 0.12 * noise, 0.45, 1.0)
            else:
                k = i - self._n_ell
                base = self._trunk_base[k]
                r = self._trunk_r[k]
                ox, oy = o[0] - base[0], o[1] - base[1]
                dx, dy = d[..., 0], d[..., 1]
                a = dx * dx + dy * dy
                b = dx * ox + dy * oy
                c = ox * ox + oy * oy - r * r
                disc = b * b - a * c
                t = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
                z = o[2] + t * d[..., 2]
                ok = (disc > 0) & (z > base[2] - 0.3) & (z < base[2] + self._trunk_h[k])
            ok &= (t > _NEAR_M) & (t < zb)
            if ok.any():
                zb[ok] = t[ok]
                idbuf[r0:r1, c0:c1][ok] = i

    # ------------------------------------------------------------------------------------ shading

    def _shade_terrain(self, p: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Linear colour (M, 3) of terrain points p (M, 3) seen at z-depths t (M,)."""
        world, tex = self.world, self.textures
        cover = world.cover
        grid = cover.grid
        x, y = p[:, 0], p[:, 1]
        footprint = t * self._pixel_angle * 1.5  # metres per pixel on the ground (roughly)
        fine = (
            0.22 * tex.grass_fine.smooth(x, y) * np.clip(1.5 - footprint / 0.03, 0.0, 1.0)
            + 0.16 * tex.grass_mid.smooth(x, y) * np.clip(1.5 - footprint / 0.12, 0.0, 1.0)
            + 0.10 * tex.ground_coarse.smooth(x, y) * np.clip(1.5 - footprint / 0.8, 0.0, 1.0)
        )
        albedo = ground_albedo(
            self.palette,
            sample_bilinear(cover.trail_dist, grid, x, y) * DIST_UNIT_M,
            sample_nearest(cover.trail_half_width, grid, x, y).astype(np.float32) * DIST_UNIT_M,
            sample_bilinear(cover.soil, grid, x, y) / 255.0,
            sample_bilinear(cover.tone, grid, x, y) / 255.0,
            sample_bilinear(cover.litter, grid, x, y) / 255.0,
            tex.edge.smooth(x, y),
            fine,
            0.45 * fine,
        )
        gx, gy = world.terrain.gradient(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        lit = sample_bilinear(self._lit, grid, x, y) * self._lit_scale
        litter = sample_bilinear(cover.litter, grid, x, y) / 255.0
        light = self.sun.light(n @ self.sun.direction, lit, 1.0 - 0.45 * litter)
        return albedo * light[:, None]

    def _shade_objects(self, ids: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Linear colour (M, 3) of object points p (M, 3) hit on primitives `ids` (M,)."""
        obj = self.world.objects
        tex = self.textures
        pal = self.palette
        out = np.empty((len(ids), 3), np.float32)
        ell = ids < self._n_ell
        grid = self.world.cover.grid
        lit_ground = sample_bilinear(self._lit, grid, p[:, 0], p[:, 1]) * self._lit_scale
        if ell.any():
            e = ids[ell]
            q = p[ell]
            n = (q - self._ell_centre[e]) * self._ell_inv_radii[e] ** 2
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            kind = obj.kind[e]
            tint = obj.tint[e]
            # Triplanar leaf texture: the three axis-plane projections blended by the normal.
            wgt = n**2
            leaf = (
                wgt[:, 0] * tex.leaf.at(q[:, 1] * 2.0, q[:, 2] * 2.0)
                + wgt[:, 1] * tex.leaf.at(q[:, 0] * 2.0 + 50.0, q[:, 2] * 2.0)
                + wgt[:, 2] * tex.leaf.at(q[:, 0] * 2.0, q[:, 1] * 2.0 + 50.0)
            )
            albedo = np.empty((len(e), 3), np.float32)
            crown = kind == KIND_CROWN
            albedo[crown] = pal.crown_colour(tint[crown]) * (0.8 + 0.3 * leaf[crown])[:, None]
            bush = kind == KIND_BUSH
            albedo[bush] = pal.bush * (0.8 + 0.4 * tint[bush] + 0.25 * leaf[bush])[:, None]
            rock = kind == KIND_ROCK
            grain = tex.grass_mid.at(q[rock, 0] + q[rock, 2], q[rock, 1] - q[rock, 2])
            albedo[rock] = pal.rock * (0.8 + 0.35 * tint[rock] + 0.12 * grain)[:, None]
            # Crowns: self-shading by the normal and darker insides; low objects: the ground's shadow.
            lit = np.where(crown, 0.55 + 0.45 * (0.5 + 0.5 * leaf), lit_ground[ell])
            sky = np.where(crown, 0.55 + 0.45 * np.clip(n[:, 2], 0.0, 1.0), 0.7 + 0.3 * np.clip(n[:, 2], 0.0, 1.0))
            out[ell] = albedo * self.sun.light(n @ self.sun.direction, lit, sky)[:, None]
        if (~ell).any():
            k = ids[~ell] - self._n_ell
            q = p[~ell]
            n = np.zeros((len(k), 3), np.float32)
            n[:, :2] = q[:, :2] - self._trunk_base[k, :2]
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
            around = np.arctan2(n[:, 1], n[:, 0]) * self._trunk_r[k] * 3.0
            bark = tex.bark.at(around + 7.0 * k, q[:, 2] * 0.25)
            albedo = pal.trunk * (0.75 + 0.35 * obj.tint[k] + 0.25 * bark)[:, None]
            out[~ell] = albedo * self.sun.light(n @ self.sun.direction, lit_ground[~ell], 0.6)[:, None]
        return out

    def _sky(self, d: np.ndarray, o: np.ndarray) -> np.ndarray:
        """Linear sky colour (M, 3) for world directions d (M, 3)."""
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        elev = np.clip(dn[:, 2], 0.0, 1.0)
        w = np.power(elev, 0.45)[:, None]
        colour = _SKY_HORIZON * (1.0 - w) + _SKY_ZENITH * w
        sun_glow = np.power(np.clip(dn @ self.sun.direction, 0.0, 1.0), 64.0)[:, None]
        colour = colour + 0.6 * sun_glow
        # Clouds on a plane 1.5 km up, thinning towards the horizon.
        up = np.maximum(dn[:, 2], 0.02)
        cx = o[0] + dn[:, 0] / up * 1500.0
        cy = o[1] + dn[:, 1] / up * 1500.0
        cloud = np.clip(self.textures.cloud.smooth(cx, cy) * 0.5 - 0.15, 0.0, 0.9) * np.clip(dn[:, 2] * 4.0, 0.0, 1.0)
        return colour * (1.0 - cloud[:, None]) + to_linear((0.93, 0.94, 0.96)) * cloud[:, None]

    # ------------------------------------------------------------------------------------ frames

    def render(self, pose_local: np.ndarray, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Render the camera image of a robot at a world-local SE(2) pose.

        Args:
            pose_local: (3,) (x, y, θ) in world-local metres / radians.
            rng: draws the sensor noise; None: no noise.

        Returns:
            rgb: (H, W, 3) uint8.
            depth_m: (H, W) float32 z-depth in metres, 0 = invalid (sky, beyond `max_depth_m`).
        """
        cam = self.camera
        T_wc = self.camera_pose(np.asarray(pose_local, dtype=np.float64))
        o = T_wc[:3, 3].astype(np.float32)
        R = T_wc[:3, :3].astype(np.float32)
        rays = self._rays_cam @ R.T  # (H, W, 3) world directions, unit z-depth
        flat = rays.reshape(-1, 3)
        t_terrain, far = self._march_image(o, rays)
        zbuf = t_terrain.reshape(cam.height_px, cam.width_px).copy()
        idbuf = np.where(np.isfinite(zbuf), _ID_TERRAIN, _ID_SKY).astype(np.int32)
        idbuf.reshape(-1)[far] = _ID_FAR_CANOPY
        self._intersect_objects(o, rays, zbuf, idbuf, T_wc)

        ids = idbuf.reshape(-1)
        t = zbuf.reshape(-1)
        colour = np.empty((len(ids), 3), np.float32)
        sky = ids == _ID_SKY
        colour[sky] = self._sky(flat[sky], o)
        ground = ids == _ID_TERRAIN
        p = o + t[ground, None] * flat[ground]
        colour[ground] = self._shade_terrain(p, t[ground])
        canopy = ids == _ID_FAR_CANOPY
        if canopy.any():
            q = o + t[canopy, None] * flat[canopy]
            leaf = self.textures.leaf.at(q[:, 0] * 0.3, q[:, 1] * 0.3)
            colour[canopy] = (
                self.palette.crown_colour(np.full(int(canopy.sum()), 0.4))
                * (0.6 + 0.12 * leaf)[:, None]
                * self.sun.exposure
            )
        hit = ids >= 0
        if hit.any():
            colour[hit] = self._shade_objects(ids[hit], o + t[hit, None] * flat[hit])
        solid = ~sky
        dist = t[solid] * np.linalg.norm(flat[solid], axis=1)
        fog = (1.0 - np.exp(-dist / _FOG_M))[:, None]
        colour[solid] = colour[solid] * (1.0 - fog) + _HAZE * fog
        colour = colour.reshape(cam.height_px, cam.width_px, 3) * self._vignette[..., None]
        if rng is not None and self.noise_std > 0:
            rgb = to_srgb_u8(colour).astype(np.float32)
            rgb += rng.normal(0.0, self.noise_std, rgb.shape).astype(np.float32)
            rgb = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        else:
            rgb = to_srgb_u8(colour)
        depth = np.where(np.isfinite(zbuf) & (zbuf <= cam.max_depth_m), zbuf, 0.0).astype(np.float32)
        return rgb, depth
