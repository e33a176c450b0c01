"""Procedural textures and the ground albedo, shared by the aerial and the ground renderers.

Structure comes from the cover rasters and from the `edge` noise, which both views sample at the same
world points (so a trail's ragged edge is the same from above and from the ground); appearance comes
from the season palette and from detail noise that each view draws on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.palette import Palette
from bevpf_core.data.world.raster import stream_rng, tileable_noise

__all__ = ["Tile", "Textures", "ground_albedo", "make_textures"]


@dataclass(frozen=True)
class Tile:
    """A periodic noise texture laid on the ground plane.

    Attributes:
        values: (N, N) float32, mean 0, std 1.
        texel_m: metres per texel (the tile repeats every N · texel_m metres).
    """

    values: np.ndarray
    texel_m: float

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Nearest-texel values at world-local points (any equal shapes)."""
        n = self.values.shape[0]
        c = np.floor(np.asarray(x) * (1.0 / self.texel_m)).astype(np.int64) % n
        r = np.floor(np.asarray(y) * (1.0 / self.texel_m)).astype(np.int64) % n
        return self.values[r, c]

    def smooth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated values at world-local points (for textures seen magnified)."""
        n = self.values.shape[0]
        u = np.asarray(x) * (1.0 / self.texel_m)
        v = np.asarray(y) * (1.0 / self.texel_m)
        c0 = np.floor(u)
        r0 = np.floor(v)
        fu = (u - c0).astype(np.float32)
        fv = (v - r0).astype(np.float32)
        c0 = c0.astype(np.int64) % n
        r0 = r0.astype(np.int64) % n
        c1 = (c0 + 1) % n
        r1 = (r0 + 1) % n
        vals = self.values
        top = vals[r0, c0] * (1 - fu) + vals[r0, c1] * fu
        bottom = vals[r1, c0] * (1 - fu) + vals[r1, c1] * fu
        return top * (1 - fv) + bottom * fv

    def grid(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Values on the outer product of x (W,) and y (H,): (H, W)."""
        n = self.values.shape[0]
        c = np.floor(np.asarray(x) * (1.0 / self.texel_m)).astype(np.int64) % n
        r = np.floor(np.asarray(y) * (1.0 / self.texel_m)).astype(np.int64) % n
        return self.values[np.ix_(r, c)]


@dataclass(frozen=True)
class Textures:
    """The noise tiles of one world.

    Attributes:
        edge: raggedness of trail edges (shared by both views).
        leaf: leaf clumps of crowns and bushes (both views; also the crowns' ragged outline).
        grass_fine, grass_mid, ground_coarse: ground detail of the ground camera, by scale.
        aerial_fine: per-pixel detail of the orthophoto.
        bark: trunk bark (ground camera).
        cloud: sky clouds (ground camera).
    """

    edge: Tile
    leaf: Tile
    grass_fine: Tile
    grass_mid: Tile
    ground_coarse: Tile
    aerial_fine: Tile
    bark: Tile
    cloud: Tile


def make_textures(seed: int) -> Textures:
    """The noise tiles of the world with this seed (about 0.2 s; deterministic)."""

    def tile(name: str, size: int, scale_px: float, texel_m: float, beta: float = 1.6) -> Tile:
        return Tile(tileable_noise(size, scale_px, stream_rng(seed, f"texture/{name}"), beta), texel_m)

    return Textures(
        edge=tile("edge", 256, 24.0, 0.25),
        leaf=tile("leaf", 256, 10.0, 0.12, beta=1.2),
        grass_fine=tile("grass_fine", 256, 6.0, 0.02, beta=0.8),
        grass_mid=tile("grass_mid", 256, 16.0, 0.08, beta=1.2),
        ground_coarse=tile("ground_coarse", 256, 32.0, 0.4),
        aerial_fine=tile("aerial_fine", 256, 8.0, 0.3, beta=1.0),
        bark=tile("bark", 128, 8.0, 0.03, beta=1.4),
        cloud=tile("cloud", 256, 48.0, 60.0, beta=2.6),
    )


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * w[..., None]


def ground_albedo(
    palette: Palette,
    trail_dist_m: np.ndarray,
    trail_half_m: np.ndarray,
    soil: np.ndarray,
    tone: np.ndarray,
    litter: np.ndarray,
    edge_noise: np.ndarray,
    detail: np.ndarray,
    trail_detail: np.ndarray,
) -> np.ndarray:
    """Linear-light albedo of the ground from its cover (all inputs of one shape S).

    Args:
        palette: the season's colours.
        trail_dist_m: distance to the nearest trail centreline.
        trail_half_m: that trail's half-width.
        soil, tone, litter: cover weights in [0, 1].
        edge_noise: the shared `Textures.edge` noise at these points (moves the trail edge by ±0.3 m).
        detail: relative brightness variation of vegetation (e.g. 0.2 · noise).
        trail_detail: relative brightness variation of the trail surface.

    Returns:
        (*S, 3) float32 albedo.
    """
    grass = _mix(palette.grass_lush, palette.grass_dry, tone)
    base = _mix(grass, palette.soil, soil)
    base = _mix(base, palette.litter, litter)
    base = base * (1.0 + detail)[..., None]
    on_trail = _smoothstep(0.3, -0.3, trail_dist_m - trail_half_m + 0.3 * edge_noise)
    # Two wheel ruts 0.65 m either side of the centreline, a grassier strip between them.
    rut = np.exp(-(((trail_dist_m - 0.65) / 0.22) ** 2)) * (trail_half_m > 1.0)
    centre = 0.35 * np.exp(-((trail_dist_m / 0.3) ** 2))
    track = _mix(np.broadcast_to(palette.trail, base.shape), palette.rut, 0.7 * rut)
    track = _mix(track, grass, centre) * (1.0 + trail_detail)[..., None]
    return _mix(base, track, on_trail).astype(np.float32)
