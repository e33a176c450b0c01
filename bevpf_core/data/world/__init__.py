"""Synthetic off-road worlds: terrain, trails, cover and objects; an aerial orthophoto; routes driven
with an RGB-D camera, wheel odometry and GPS; written as a GeoTIFF, ROS 2 bags and a dataset manifest (`dataset.yaml`).

The aerial and the ground views are rendered from the same cover rasters and objects (shared
structure) with different palettes, seasons and sun (different appearance), as real cross-view
pairs are. Usage::

    from bevpf_core.data.dataset import load_dataset
    from bevpf_core.data.world import generate_world
    record = generate_world("small", seed=0, out_dir="worlds/small")   # also worlds/small/dataset.yaml
    train = load_dataset("worlds/small").in_split("train")

Modules, by concern: `presets` (typed parameters), `raster` (grids, noise), `terrain`, `trails`,
`cover` (ground cover and objects), `scene` (the `World`), `palette` / `shading` (colours, light,
textures), `aerial` (orthophoto, shadows), `render` (ground RGB-D camera), `assets` (a world prepared
for rendering), `routes`, `sensors` (odometry, GPS), `generate` (the whole world on disk),
`contact_sheet`, `bench`.
"""

from bevpf_core.data.world.assets import WorldAssets, build_assets, prepare_world
from bevpf_core.data.world.generate import (
    WorldRecord,
    RouteLog,
    generate_world,
    load_world_record,
)
from bevpf_core.data.world.presets import PRESETS, WorldConfig, preset
from bevpf_core.data.world.render import Camera, GroundRenderer
from bevpf_core.data.world.scene import World, make_world

__all__ = [
    "PRESETS",
    "Camera",
    "GroundRenderer",
    "WorldRecord",
    "RouteLog",
    "World",
    "WorldAssets",
    "WorldConfig",
    "build_assets",
    "generate_world",
    "load_world_record",
    "make_world",
    "prepare_world",
    "preset",
]
