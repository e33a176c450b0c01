"""The terrain heightfield: fractal noise with gentle relief, sampled bilinearly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.presets import TerrainConfig
from bevpf_core.data.world.raster import Grid, fractal_noise, sample_bilinear

__all__ = ["Heightfield", "make_heightfield"]


@dataclass(frozen=True)
class Heightfield:
    """Terrain height above an arbitrary datum on a north-up grid (see `raster` for the convention).

    Attributes:
        grid: the raster geometry (`res_m` = `TerrainConfig.res_m`).
        z_m: (H, W) float32 heights in metres.
        max_slope: the largest |gradient| of `z_m` (rise over run), a Lipschitz bound for ray marching.
    """

    grid: Grid
    z_m: np.ndarray
    max_slope: float

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain height (float32 metres) at world-local points (x, y), any equal shapes."""
        return sample_bilinear(self.z_m, self.grid, x, y)

    def gradient(self, x: np.ndarray, y: np.ndarray, step_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(∂z/∂x, ∂z/∂y) by central differences over `step_m` (default: one grid cell)."""
        h = self.grid.res_m if step_m is None else step_m
        dzdx = (self.height(x + h, y) - self.height(x - h, y)) / (2 * h)
        dzdy = (self.height(x, y + h) - self.height(x, y - h)) / (2 * h)
        return dzdx, dzdy

    def normals(self) -> np.ndarray:
        """(H, W, 3) float32 unit normals (east, north, up) of every grid cell."""
        gy, gx = np.gradient(self.z_m, self.grid.res_m)  # rows run south: ∂z/∂y = -∂z/∂row
        n = np.stack([-gx, gy, np.ones_like(gx)], axis=-1)
        return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def make_heightfield(config: TerrainConfig, size_m: tuple[float, float], rng: np.random.Generator) -> Heightfield:
    """A heightfield covering a world of `size_m` (east–west, north–south) metres.

    Args:
        config: relief, feature scale and roughness.
        size_m: world extent in metres.
        rng: the terrain's random stream.

    Returns:
        The heightfield, heights with standard deviation `config.relief_m` around 0.
    """
    grid = Grid.covering(size_m, config.res_m)
    noise = fractal_noise(grid.shape, config.feature_scale_m / config.res_m, config.octaves, config.persistence, rng)
    z = (noise * config.relief_m).astype(np.float32)
    gy, gx = np.gradient(z, config.res_m)
    return Heightfield(grid=grid, z_m=z, max_slope=float(np.sqrt(gx**2 + gy**2).max()))
