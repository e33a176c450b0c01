"""Fixtures of the localization tests: a one-route synthetic world, a tiny network, a random-weight
`lite` checkpoint in the training checkpoint format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.networks.model import BevPatchNet, seeded_model


def one_route_world(out: Path) -> Path:
    """Generate a 200 m world with one 45 m route (34 frames at 2 Hz, ground truth, GPS); returns `out`."""
    from bevpf_core.data.world.generate import generate_world
    from bevpf_core.data.world.presets import WorldConfig, preset

    values = preset("small").model_dump()
    values.update(name="localization_test", size_m=(200.0, 200.0))
    values["trails"].update(node_spacing_m=40.0, max_edge_m=100.0)
    values["drive"].update(num_train=1, num_seen_test=0, num_unseen_test=0, length_m=(40.0, 50.0))
    generate_world(WorldConfig.model_validate(values), 0, out, workers=1, progress=False)
    return out


def save_weights_checkpoint(net: BevPatchNet, path: Path) -> Path:
    """Write `net` as a weights export that `bevpf_core.training.checkpoint.load_checkpoint` reads."""
    from bevpf_core.training.checkpoint import CHECKPOINT_FORMAT

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "kind": "weights",
            "model_config": net.config.model_dump(mode="json"),
            "model": net.state_dict(),
        },
        path,
    )
    return path


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    """The folder of the one-route world (manifest.yaml, aerial.tif, bags/route_00)."""
    return one_route_world(tmp_path_factory.mktemp("localization") / "world")


@pytest.fixture(scope="session")
def world_map(world) -> GeoMap:
    return GeoMap.open(world / "aerial.tif")


@pytest.fixture(scope="session")
def world_log(world):
    log = BagLog.open(world / "bags" / "route_00")
    yield log
    log.close()


@pytest.fixture(scope="session")
def tiny_net(tiny_model_config) -> BevPatchNet:
    return seeded_model(tiny_model_config())


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Run these tests on one torch thread, restoring the setting after each test.

    Nothing here is timed. On the 2-core test machines other work (a training run, another suite)
    often holds a core, and two OpenMP threads then wait on each other: the tiny network's aerial
    forward took 430 ms on two threads against 3 ms on one.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
