"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bevpf_core.config.model import ModelConfig

REAL_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    """The real third-party data of `../shared/data/real` (see its README for sources and licences)."""
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real test data not found at {REAL_DATA_DIR}")
    return REAL_DATA_DIR


def cuda_devices() -> list[str]:
    return ["cuda"] if torch.cuda.is_available() else []


@pytest.fixture(params=["cpu", *cuda_devices()])
def device(request) -> torch.device:
    """Each test using this fixture runs on the CPU and, where present, on CUDA."""
    return torch.device(request.param)


def _tiny_model_config(**changes) -> ModelConfig:
    """A network small enough to train in tests: timm's `test_convnext` backbones, 64² ground image,
    32² BEV (9.6 m at 0.3 m/px), 128² aerial crop (38 m), D = 8."""
    values = dict(
        name="tiny",
        ground_backbone="test_convnext",
        freeze_ground_backbone=False,
        ground_image_px=64,
        ground_hidden_dim=16,
        lift_upsample=1,
        bev_cells=32,
        bev_hidden_dim=16,
        bev_residual_blocks=2,
        aerial_backbone="test_convnext",
        freeze_aerial_backbone=False,
        aerial_crop_px=128,
        aerial_proj_dims=(8, 8, 8),
        feature_dim=8,
        dropout=0.0,
    )
    values.update(changes)
    return ModelConfig(**values)


@pytest.fixture(scope="session")
def tiny_model_config():
    """A factory of the tiny network config (keyword arguments override fields)."""
    return _tiny_model_config
