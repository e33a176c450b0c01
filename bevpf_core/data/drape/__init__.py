"""Draped worlds: RGB-D ground drives rendered from a real aerial photo, written as a dataset.

The photo is draped on the terrain, vegetation and objects are raised to heights (from a canopy
height or surface model when given, otherwise estimated from the photo: darkness, texture,
greenness), routes are planned over the open ground, and drifting wheel odometry, GPS and ground
truth are simulated along them. Usage::

    from bevpf_core.data.dataset import load_dataset
    from bevpf_core.data.drape import drape_world
    drape_world("farm_ortho.tif", "datasets/farm", seed=0)        # dataset.yaml, map.tif, bags/, …
    train = load_dataset("datasets/farm").in_split("train")

Modules, by concern: `heights` (terrain and object heights), `render` (the ground RGB-D camera over
the draped heightfield), `routes` (planning over open ground, train / unseen regions), `generate`
(the dataset on disk). `bevpf world drape` is the command line.
"""

from bevpf_core.data.drape.generate import (
    DrapeResult,
    drape_world,
    load_photo,
    split_counts,
)
from bevpf_core.data.drape.heights import (
    HeightModel,
    PhotoHeightConfig,
    estimate_heights,
)
from bevpf_core.data.drape.render import Appearance, DrapeRenderer
from bevpf_core.data.drape.routes import DrapeRoute, make_plan_grid, plan_routes

__all__ = [
    "Appearance",
    "DrapeRenderer",
    "DrapeResult",
    "DrapeRoute",
    "HeightModel",
    "PhotoHeightConfig",
    "drape_world",
    "estimate_heights",
    "load_photo",
    "make_plan_grid",
    "plan_routes",
    "split_counts",
]
