"""Fixtures of the training tests: a `small` synthetic world (generated once per session), a tiny
network config and a matching training config."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bevpf_core.config.model import ModelConfig
from bevpf_core.config.training import TrainingConfig


@pytest.fixture(scope="session")
def small_world(tmp_path_factory) -> Path:
    """The folder of a `small` world (seed 0): 4 short routes (train, train, seen_test, unseen_test)."""
    from bevpf_core.data.world.generate import generate_world

    out = tmp_path_factory.mktemp("training") / "small_world"
    generate_world("small", 0, out, workers=1, progress=False)
    return out


def tiny_training_config(**changes) -> TrainingConfig:
    """Training settings that fit the tiny network's 128-px crop and keep runs short."""
    values = dict(
        epochs=1,
        batch_size=2,
        num_workers=0,
        warmup_steps=0,
        lr=1e-3,
        backbone_lr_scale=1.0,
        negatives=dict(count=15, crop_margin_px=8, max_dist_m=30.0),
        augment=dict(crop_center_jitter_px=16.0),
        validation=dict(max_frames_per_split=4, batch_size=4),
    )
    values.update(changes)
    return TrainingConfig.model_validate(values)


@pytest.fixture
def seeded():
    """Seed the global generator that `nn.Module` initialisation draws from, then restore it."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


@pytest.fixture
def tiny_model(tiny_model_config) -> ModelConfig:
    return tiny_model_config()


@pytest.fixture
def training_config():
    """A factory: `training_config(**changes)` → a `TrainingConfig` for the tiny network."""
    return tiny_training_config
