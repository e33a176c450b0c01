"""Ground RGB-D views of an aerial photo draped on a heightfield (terrain + raised vegetation/objects).

Per pixel a ray leaves the onboard camera (`bevpf_core.data.world.render.Camera`, the synthetic
worlds' camera); the first crossing of the heightfield is found by marching the ray in geometrically
growing steps over the part of the ray between the heightfield's ceiling and floor, then refining
the crossing by regula falsi. As in `world.render.GroundRenderer`, every other row and column is
marched in full and the other pixels bracket their hit between their coarse neighbours' hits.

Colour is the photo at the hit point (bilinear, in linear light), lit by a Lambert term from the
heightfield's normal and a per-route sun, normalised so that flat open ground keeps the photo's
brightness; raised objects therefore show lit and shaded sides, darkened towards their foot, with a
leafy noise so their sides are not plain smears of the crown's edge colour. Near the camera, where the
photo is coarser than a camera pixel, a fine procedural texture modulates the ground's luminance.
Each route has its own `Appearance` (white balance, gamma, brightness, saturation, sun), so a ground
view is not a copy of the aerial's colours. The sky is a gradient; far hits fade into haze.

Depth is the z-depth in the optical frame (distance along the optical axis), 0 where nothing is hit
within the camera's `max_depth_m` (sky, far terrain).

Convention: map-local frame = UTM − `GeoMap.origin_utm` (x east, y north, metres), z up = elevation
of `HeightModel.terrain_m` (metres). Robot frame x forward, y left, z up, origin on the terrain under
the robot, pitched and rolled with the terrain slope; heading θ counter-clockwise from east, radians.
Camera optical frame z forward, x right, y down; `T_robot_camera` maps it into the robot frame.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevpf_core.data.drape.heights import HeightModel
from bevpf_core.data.world.raster import tileable_noise
from bevpf_core.data.world.render import Camera, attitude_on_slope, coarse_fine_grid, first_crossing
from bevpf_core.geo.geomap import GeoMap

__all__ = ["Appearance", "DrapeRenderer"]

_NEAR_M = 0.25
_FAR_M = 500.0  # horizontal reach of the march (depth beyond max_depth_m is 0 but the colour is drawn)
_MARCH_STEPS = 80
_REFINE_STEPS = 5
_BRACKET_STEPS = 6
_BRACKET_MAX_RATIO = 1.3
_FOG_M = 1500.0
_DETAIL_FOOTPRINT_M = 0.12  # ground detail fades out where a camera pixel covers more than this
_NOISE_PX = 256
_BORDER_PX = 2  # objects are cut here, so the heightfield beyond the map (border padding) is flat


def _to_linear(srgb: np.ndarray) -> np.ndarray:
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _to_srgb(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, linear * 12.92, 1.055 * linear ** (1 / 2.4) - 0.055).astype(np.float32)


@dataclass(frozen=True)
class Appearance:
    """The colour and light of one ground recording (drawn per route).

    Attributes:
        wb_gain: (r, g, b) white-balance gains on linear colour.
        gamma: exponent on the sRGB values (>1 darker mid-tones, more contrast in highlights).
        brightness: exposure gain on linear colour.
        saturation: 1 keeps the colours, <1 greyer, >1 more vivid.
        sun_azimuth_rad: direction towards the sun, counter-clockwise from east.
        sun_elevation_rad: sun elevation above the horizon.
        ambient: share of diffuse sky light in [0, 1] (lights the shaded sides).
        noise_std: per-pixel sensor noise std, 8-bit levels.
    """

    wb_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    brightness: float = 1.0
    saturation: float = 1.0
    sun_azimuth_rad: float = 2.6
    sun_elevation_rad: float = 0.8
    ambient: float = 0.45
    noise_std: float = 2.0

    @staticmethod
    def draw(rng: np.random.Generator) -> Appearance:
        """A random appearance: white balance ±8 %, gamma 0.8–1.25, brightness 0.75–1.25, saturation
        0.75–1.2, sun anywhere at 25–65° elevation."""
        gains = np.exp(rng.normal(0.0, 0.08, 3))
        gains /= np.exp(np.log(gains).mean())  # keep the mean gain at 1; brightness is separate
        return Appearance(
            wb_gain=tuple(float(g) for g in gains),
            gamma=float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))),
            brightness=float(rng.uniform(0.75, 1.25)),
            saturation=float(rng.uniform(0.75, 1.2)),
            sun_azimuth_rad=float(rng.uniform(-np.pi, np.pi)),
            sun_elevation_rad=float(np.radians(rng.uniform(25.0, 65.0))),
            ambient=float(rng.uniform(0.35, 0.55)),
            noise_std=float(rng.uniform(1.0, 3.0)),
        )

    def as_dict(self) -> dict[str, float | list[float]]:
        """Plain data for YAML (rounded)."""
        out = {k: (list(np.round(v, 4)) if isinstance(v, tuple) else round(float(v), 4)) for k, v in asdict(self).items()}
        return {k: ([float(x) for x in v] if isinstance(v, list) else v) for k, v in out.items()}


class DrapeRenderer:
    """Renders RGB-D frames of a draped photo from robot poses.

    Args:
        geomap: the map (photo, validity, grid; map-local frame).
        heights: its `HeightModel` on the same grid.
        camera: the onboard camera (`Camera.of(CameraConfig())`).
        appearance: the recording's colour and light.

    Usage::

        renderer = DrapeRenderer(geomap, heights, Camera.of(CameraConfig()), Appearance.draw(rng))
        rgb, depth_m = renderer.render(np.array([x_local, y_local, yaw_rad]), rng)
    """

    def __init__(self, geomap: GeoMap, heights: HeightModel, camera: Camera, appearance: Appearance) -> None:
        h, w = geomap.shape
        if heights.terrain_m.shape != (h, w) or heights.object_m.shape != (h, w):
            raise ValueError(f"heights {heights.terrain_m.shape} do not match the map {geomap.shape}")
        self.camera = camera
        self.appearance = appearance
        self._res = float(geomap.res_m_per_px)
        self._half_w_m = w * self._res / 2.0
        self._half_h_m = h * self._res / 2.0
        terrain = heights.terrain_m.astype(np.float32)
        objects = heights.object_m.astype(np.float32).copy()
        objects[:_BORDER_PX] = objects[-_BORDER_PX:] = 0.0
        objects[:, :_BORDER_PX] = objects[:, -_BORDER_PX:] = 0.0
        surface = terrain + objects
        self._terrain_np = terrain
        self._surface = torch.from_numpy(surface)[None, None]  # (1, 1, H, W)
        photo, valid = geomap.full_raster()
        self._z_ceiling = float(surface.max()) + 0.25
        self._z_floor = float(terrain[valid].min() if valid.any() else terrain.min()) - 0.25
        # Normals of the surface: (−∂z/∂x, −∂z/∂y, 1) normalised (x east, y north; rows run south).
        dz_dy_rows, dz_dx = np.gradient(surface, self._res)
        n = np.stack([-dz_dx, dz_dy_rows, np.ones_like(surface)], axis=0)
        n /= np.linalg.norm(n, axis=0, keepdims=True)
        # Tallest object within ~2 m: the reference for darkening an object's sides towards its foot.
        from scipy.ndimage import maximum_filter

        peak = maximum_filter(objects, size=max(3, round(2.0 / self._res) | 1))
        colour = _to_linear(photo.astype(np.float32) / 255.0)
        fill = colour[valid].mean(axis=0) if valid.any() else np.full(3, 0.3, np.float32)
        colour[~valid] = fill
        shade = np.concatenate(
            [
                np.moveaxis(colour, -1, 0),  # (3, H, W)
                n.astype(np.float32),  # (3, H, W)
                terrain[None],
                peak[None],
                valid[None].astype(np.float32),
            ],
            axis=0,
        )
        self._shade_maps = torch.from_numpy(np.ascontiguousarray(shade, dtype=np.float32))[None]  # (1, 9, H, W)
        self._haze = (0.6 * fill + 0.4 * np.array([0.62, 0.68, 0.76], np.float32)).astype(np.float32)
        noise_rng = np.random.default_rng(12345)  # fixed detail texture: part of the renderer, not the route
        self._detail = tileable_noise(_NOISE_PX, 24.0, noise_rng, beta=1.2)
        self._leaf = tileable_noise(_NOISE_PX, 12.0, noise_rng, beta=1.4)

        cam = camera
        u, v = np.meshgrid(np.arange(cam.width_px, dtype=np.float64), np.arange(cam.height_px, dtype=np.float64))
        x_n = (u - cam.K[0, 2]) / cam.K[0, 0]
        y_n = (v - cam.K[1, 2]) / cam.K[1, 1]
        self._rays_cam = np.stack([x_n, y_n, np.ones_like(x_n)], axis=-1).astype(np.float32)  # (H, W, 3), z = 1
        self._pixel_angle = float(1.0 / cam.K[0, 0])
        vignette = 1.0 - 0.2 * (x_n**2 + y_n**2) / max(1e-6, float((x_n**2 + y_n**2).max()))
        self._vignette = vignette.astype(np.float32)
        self._coarse_index, self._nb_rows, self._nb_cols, self._is_coarse = coarse_fine_grid(cam.height_px, cam.width_px)

    def with_appearance(self, appearance: Appearance) -> DrapeRenderer:
        """A renderer sharing this one's maps (read-only) with another appearance."""
        other = copy.copy(self)
        other.appearance = appearance
        return other

    # ------------------------------------------------------------------------------------ geometry

    def terrain_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear terrain elevation (metres) at map-local points (any equal shapes), clamped at the border."""
        h, w = self._terrain_np.shape
        col = np.clip((np.asarray(x, np.float64) + self._half_w_m) / self._res - 0.5, 0, w - 1.001)
        row = np.clip((self._half_h_m - np.asarray(y, np.float64)) / self._res - 0.5, 0, h - 1.001)
        c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
        fc, fr = col - c0, row - r0
        t = self._terrain_np
        top = t[r0, c0] * (1 - fc) + t[r0, c0 + 1] * fc
        bottom = t[r0 + 1, c0] * (1 - fc) + t[r0 + 1, c0 + 1] * fc
        return top * (1 - fr) + bottom * fr

    def robot_pose(self, pose_local: np.ndarray) -> np.ndarray:
        """T_map_robot (4, 4) float64 of a robot at map-local SE(2) pose (x, y, θ) on the terrain.

        The robot's x axis climbs the slope along its heading and its y axis the slope across it
        (slopes over ±1 m, a ~2 m wheelbase).
        """
        x, y, yaw = (float(v) for v in pose_local)
        z = float(self.terrain_at(np.array(x), np.array(y)))
        gx = float(self.terrain_at(np.array(x + 1.0), np.array(y)) - self.terrain_at(np.array(x - 1.0), np.array(y))) / 2
        gy = float(self.terrain_at(np.array(x), np.array(y + 1.0)) - self.terrain_at(np.array(x), np.array(y - 1.0))) / 2
        return attitude_on_slope(x, y, z, yaw, gx, gy)

    def camera_pose(self, pose_local: np.ndarray) -> np.ndarray:
        """T_map_camera (4, 4) float64 for a robot at map-local SE(2) pose (x, y, θ)."""
        return self.robot_pose(pose_local) @ self.camera.T_robot_camera

    def _grid(self, x: Tensor, y: Tensor) -> Tensor:
        return torch.stack([x / self._half_w_m, -y / self._half_h_m], dim=-1)

    def _gap(self, o: np.ndarray, d: Tensor, t: Tensor) -> Tensor:
        """Height (M, K) of the ray points o + t·d above the heightfield; d (M, 3), t (M, K)."""
        ox, oy, oz = (float(v) for v in o)
        grid = self._grid(ox + t * d[:, 0:1], oy + t * d[:, 1:2])
        h = F.grid_sample(self._surface, grid[None], mode="bilinear", padding_mode="border", align_corners=False)
        return oz + t * d[:, 2:3] - h[0, 0]

    def _interval(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per ray (N, 3) the z-depth interval [t0, t1] between the heightfield's ceiling and floor."""
        dz = d[:, 2].astype(np.float64)
        horiz = np.maximum(np.hypot(d[:, 0], d[:, 1]).astype(np.float64), 1e-9)
        t_far = _FAR_M / horiz
        oz = float(o[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            down = dz < 0
            t0 = np.where(down & (oz > self._z_ceiling), (oz - self._z_ceiling) / -dz, _NEAR_M)
            t1 = np.where(down, (oz - self._z_floor) / -dz, np.where(dz > 0, (self._z_ceiling - oz) / dz, t_far))
        t0 = np.maximum(t0, _NEAR_M)
        t1 = np.minimum(t1, t_far)
        return t0.astype(np.float32), t1.astype(np.float32)

    def _march(
        self, o: np.ndarray, d: np.ndarray, t0: np.ndarray, t1: np.ndarray, steps: int, above_first: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """First crossing among `steps` geometric samples of [t0, t1] per ray, refined by regula falsi.

        Args:
            o: (3,) origin. d: (M, 3) directions with unit z-depth. t0, t1: (M,) interval.
            steps: samples per ray. above_first: the first sample must be above the surface (a
                bracket from a guess); else the ray's start counts as above it (the camera is).

        Returns:
            t (M,) float32 (inf where no crossing), found (M,) bool.
        """
        m = len(d)
        t_out = np.full(m, np.inf, np.float32)
        ok = t1 > t0
        found = np.zeros(m, bool)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return t_out, found
        dt = torch.from_numpy(np.ascontiguousarray(d[idx], dtype=np.float32))
        a = torch.from_numpy(t0[idx])[:, None]
        b = torch.from_numpy(t1[idx])[:, None]
        frac = torch.linspace(0.0, 1.0, steps)[None, :]
        ts = a * (b / a) ** frac  # (M, K) geometric samples
        g = self._gap(o, dt, ts)
        _, sel, t_final = first_crossing(lambda rays, t: self._gap(o, rays, t), dt, ts, g, _REFINE_STEPS, above_first)
        if sel.numel() == 0:
            return t_out, found
        rows = idx[sel.numpy()]
        t_out[rows] = t_final[:, 0].numpy()
        found[rows] = True
        return t_out, found

    def _march_full(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        t0, t1 = self._interval(o, d)
        t, _ = self._march(o, d, t0, t1, _MARCH_STEPS, False)
        return t

    def _march_image(self, o: np.ndarray, flat: np.ndarray) -> np.ndarray:
        """z-depth (H·W,) of the first hit of every pixel's ray (inf: none), coarse to fine."""
        cam = self.camera
        t = np.full(cam.height_px * cam.width_px, np.inf, np.float32)
        coarse = self._coarse_index
        t_c = self._march_full(o, flat[coarse.ravel()])
        t[coarse.ravel()] = t_c
        t_c = t_c.reshape(coarse.shape)
        nb = t_c[self._nb_rows, self._nb_cols].reshape(-1, 4)
        rest = ~self._is_coarse
        all_sky = np.isinf(nb).all(axis=-1)
        with np.errstate(invalid="ignore"):
            smooth = nb.max(axis=-1) <= _BRACKET_MAX_RATIO * nb.min(axis=-1)
        bracket = rest & np.isfinite(nb).all(axis=-1) & smooth
        full = rest & ~all_sky & ~bracket
        idx = np.flatnonzero(bracket)
        if idx.size:
            lo = np.maximum(nb[idx].min(axis=1) * 0.85, _NEAR_M * 0.5).astype(np.float32)
            hi = (nb[idx].max(axis=1) * 1.15).astype(np.float32)
            t_b, found = self._march(o, flat[idx], lo, hi, _BRACKET_STEPS, True)
            t[idx[found]] = t_b[found]
            full[idx[~found]] = True
        idx = np.flatnonzero(full)
        if idx.size:
            t[idx] = self._march_full(o, flat[idx])
        return t

    # ------------------------------------------------------------------------------------- shading

    def _sun(self) -> np.ndarray:
        a = self.appearance
        ce = np.cos(a.sun_elevation_rad)
        return np.array(
            [ce * np.cos(a.sun_azimuth_rad), ce * np.sin(a.sun_azimuth_rad), np.sin(a.sun_elevation_rad)], np.float32
        )

    def _noise_at(self, tile: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear samples of a periodic noise tile at continuous tile coordinates (u: column, v: row)."""
        u0, v0 = np.floor(u), np.floor(v)
        fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
        c0, r0 = u0.astype(np.int64) % _NOISE_PX, v0.astype(np.int64) % _NOISE_PX
        c1, r1 = (c0 + 1) % _NOISE_PX, (r0 + 1) % _NOISE_PX
        top = tile[r0, c0] * (1 - fu) + tile[r0, c1] * fu
        bottom = tile[r1, c0] * (1 - fu) + tile[r1, c1] * fu
        return top * (1 - fv) + bottom * fv

    def _shade(self, p: np.ndarray, dist: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Linear colour (N, 3) of hit points p (N, 3) at distance `dist` with pixel footprint (N,) m."""
        pt = torch.from_numpy(np.ascontiguousarray(p[:, :2], dtype=np.float32))
        grid = self._grid(pt[:, 0], pt[:, 1])[None, None]  # (1, 1, N, 2)
        # Bicubic: bilinear interpolation of a coarse photo shows its pixel grid on the near ground.
        s = F.grid_sample(self._shade_maps, grid, mode="bicubic", padding_mode="border", align_corners=False)
        s = s[0, :, 0].numpy().T  # (N, 9)
        albedo, normal, terrain, peak, valid = s[:, :3], s[:, 3:6], s[:, 6], s[:, 7], s[:, 8]
        normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-6)
        a = self.appearance
        sun = self._sun()
        lambert = a.ambient + (1.0 - a.ambient) * np.maximum(normal @ sun, 0.0)
        light = lambert / (a.ambient + (1.0 - a.ambient) * max(float(sun[2]), 0.05))
        # Raised objects: darker towards their foot (self-occlusion), leafy noise on their sides.
        rel = np.clip((p[:, 2] - terrain) / np.maximum(peak, 1e-3), 0.0, 1.0)
        is_obj = peak > 0.5
        occl = np.where(is_obj, 0.45 + 0.55 * rel, 1.0)
        leaf = self._noise_at(self._leaf, (p[:, 0] + p[:, 1]) * 6.0, p[:, 2] * 6.0)
        side = np.clip(1.0 - normal[:, 2], 0.0, 1.0)
        leafy = np.where(is_obj, 1.0 + 0.22 * leaf * (0.3 + 0.7 * side), 1.0)
        # Ground detail: finer than the photo, faded out with the pixel footprint.
        fade = np.clip(1.0 - footprint / _DETAIL_FOOTPRINT_M, 0.0, 1.0) * (~is_obj)
        detail = 1.0 + 0.16 * fade * self._noise_at(self._detail, p[:, 0] * 10.0, p[:, 1] * 10.0)
        colour = albedo * (light * occl * leafy * detail)[:, None]
        colour = np.where(valid[:, None] > 0.5, colour, self._haze)
        outside = (np.abs(p[:, 0]) > self._half_w_m) | (np.abs(p[:, 1]) > self._half_h_m)
        fog = 1.0 - np.exp(-dist / _FOG_M)
        fog = np.where(outside, np.maximum(fog, 0.6), fog)[:, None]
        return (colour * (1.0 - fog) + self._haze * fog).astype(np.float32)

    def _sky(self, d: np.ndarray) -> np.ndarray:
        """Linear sky colour (N, 3) of world directions d (N, 3)."""
        elev = d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        k = np.clip(elev / 0.6, 0.0, 1.0)[:, None] ** 0.7
        zenith = np.array([0.20, 0.33, 0.66], np.float32)
        horizon = np.array([0.62, 0.68, 0.78], np.float32)
        sun = self._sun()
        glow = np.clip((d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)) @ sun, 0.0, 1.0) ** 8
        return (horizon * (1 - k) + zenith * k + 0.25 * glow[:, None]).astype(np.float32)

    # -------------------------------------------------------------------------------------- render

    def render(self, pose_local: np.ndarray, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Render the camera image of a robot at a map-local SE(2) pose.

        Args:
            pose_local: (3,) (x, y, θ): map-local metres, radians CCW from east.
            rng: draws the sensor noise; None: no noise.

        Returns:
            rgb: (H, W, 3) uint8.
            depth_m: (H, W) float32 z-depth in the optical frame, metres, 0 = invalid (sky or
                beyond `camera.max_depth_m`).
        """
        cam = self.camera
        T = self.camera_pose(np.asarray(pose_local, dtype=np.float64))
        o = T[:3, 3].astype(np.float32)
        R = T[:3, :3].astype(np.float32)
        flat = (self._rays_cam @ R.T).reshape(-1, 3)  # (H·W, 3) map-frame directions, unit z-depth
        t = self._march_image(o, flat)
        hit = np.isfinite(t)
        colour = np.empty((len(t), 3), np.float32)
        colour[~hit] = self._sky(flat[~hit])
        if hit.any():
            d = flat[hit]
            ray_len = np.linalg.norm(d, axis=1)
            dist = t[hit] * ray_len
            p = o + t[hit, None] * d
            colour[hit] = self._shade(p, dist, dist * self._pixel_angle)
        a = self.appearance
        colour = colour.reshape(cam.height_px, cam.width_px, 3) * self._vignette[..., None]
        colour = colour * np.asarray(a.wb_gain, np.float32) * a.brightness
        srgb = _to_srgb(colour) ** a.gamma
        grey = srgb.mean(axis=-1, keepdims=True)
        srgb = grey + a.saturation * (srgb - grey)
        rgb = srgb * 255.0
        if rng is not None and a.noise_std > 0:
            rgb = rgb + rng.normal(0.0, a.noise_std, rgb.shape).astype(np.float32)
        rgb = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        z = t.reshape(cam.height_px, cam.width_px)
        depth = np.where(np.isfinite(z) & (z <= cam.max_depth_m), z, 0.0).astype(np.float32)
        return rgb, depth
