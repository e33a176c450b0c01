"""A generated world: terrain, trails, ground cover and objects, placed in a real UTM zone."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.cover import CoverRasters, Objects, canopy_rasters, make_cover, make_objects
from bevpf_core.data.world.presets import WorldConfig
from bevpf_core.data.world.raster import Grid, stream_rng
from bevpf_core.data.world.terrain import Heightfield, make_heightfield
from bevpf_core.data.world.trails import TrailNetwork, make_trail_network

__all__ = ["World", "make_world"]


@dataclass(frozen=True)
class World:
    """Everything the aerial and the ground views are rendered from.

    Convention: world-local coordinates are metres east/north of the south-west corner; the UTM
    position of a local point p is `origin_utm + p` (float64), headings are the same in both frames.

    Attributes:
        config: the parameters.
        seed: the seed.
        terrain: the heightfield.
        trails: the trail network.
        cover: the ground-cover rasters.
        objects: trees, bushes and rocks.
    """

    config: WorldConfig
    seed: int
    terrain: Heightfield
    trails: TrailNetwork
    cover: CoverRasters
    objects: Objects

    @property
    def size_m(self) -> tuple[float, float]:
        return self.config.size_m

    @property
    def origin_utm(self) -> np.ndarray:
        """(2,) float64 UTM easting, northing of the world's south-west corner."""
        return np.array([self.config.west_utm, self.config.north_utm - self.config.size_m[1]], dtype=np.float64)

    def to_utm(self, pose_local: np.ndarray) -> np.ndarray:
        """(..., 3) world-local poses (x, y, θ) → float64 UTM poses (easting, northing, θ)."""
        out = np.array(pose_local, dtype=np.float64, copy=True)
        out[..., :2] += self.origin_utm
        return out


def make_world(config: WorldConfig, seed: int) -> World:
    """Generate the static world (no images yet) for `config` and `seed`, deterministically.

    Each part draws from its own named random stream (`raster.stream_rng`), so changing one part's
    parameters leaves the others' random draws unchanged.
    """
    terrain = make_heightfield(config.terrain, config.size_m, stream_rng(seed, "terrain"))
    trails = make_trail_network(config.trails, config.size_m, stream_rng(seed, "trails"))
    grid = Grid.covering(config.size_m, config.aerial_res_m_per_px)
    trail_dist, trail_half, soil, tone, forest = make_cover(config.cover, grid, trails, stream_rng(seed, "cover"))
    objects = make_objects(
        config.cover, config.size_m, grid, terrain, trail_dist, trail_half, forest, stream_rng(seed, "objects")
    )
    litter, canopy_top = canopy_rasters(objects, grid, terrain)
    cover = CoverRasters(grid, trail_dist, trail_half, soil, tone, forest, litter, canopy_top)
    return World(config=config, seed=seed, terrain=terrain, trails=trails, cover=cover, objects=objects)
