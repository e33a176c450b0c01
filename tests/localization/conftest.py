"""Fixtures of the localization tests: a one-route synthetic world, a tiny network, a random-weight
`lite` checkpoint in the training checkpoint format."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.networks.model import BevPatchNet, seeded_model
from tests.worlds import small_world


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    """The folder of the one-route world (dataset.yaml, world.yaml, aerial.tif, bags/route_00)."""
    return small_world(tmp_path_factory.mktemp("localization") / "world", "localization_test")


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
