"""A world prepared for rendering its ground views: what `generate` hands to its rendering processes
and what `contact_sheet` and `bench` render sample frames from.

It has a module of its own so that the modules rendering from it need not import `generate`, which
writes the whole world (and draws the contact sheet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.aerial import TopView, cast_shadows, splat_objects
from bevpf_core.data.world.palette import Sun
from bevpf_core.data.world.presets import WorldConfig
from bevpf_core.data.world.render import Camera, GroundRenderer
from bevpf_core.data.world.scene import World, make_world
from bevpf_core.data.world.shading import Textures, make_textures

__all__ = ["WorldAssets", "build_assets", "prepare_world"]


@dataclass(frozen=True)
class WorldAssets:
    """A world with what rendering its ground views needs (what a rendering process receives).

    Attributes:
        world: the world.
        textures: its noise tiles.
        ground_lit: (H, W) uint8 sunlit share (255 = full sun) of the ground for the ground recording's sun.
    """

    world: World
    textures: Textures
    ground_lit: np.ndarray

    def renderer(self, camera: Camera | None = None) -> GroundRenderer:
        return GroundRenderer(self.world, self.textures, self.ground_lit, camera)


def prepare_world(config: WorldConfig, seed: int) -> tuple[WorldAssets, TopView]:
    """Generate the world for (config, seed) and prepare it for rendering (seconds for `demo`).

    Returns:
        The assets and the objects seen from above (for `aerial.render_orthophoto`).
    """
    world = make_world(config, seed)
    textures = make_textures(seed)
    top = splat_objects(world, textures)
    lit = cast_shadows(top.top_m, top.bottom_m, None, world.cover.grid, Sun.of(config.ground))
    return WorldAssets(world, textures, np.round(lit * 255.0).astype(np.uint8)), top


def build_assets(config: WorldConfig, seed: int) -> WorldAssets:
    """`prepare_world` without the top view."""
    return prepare_world(config, seed)[0]
