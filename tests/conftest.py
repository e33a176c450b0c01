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


NO_CUDA_REASON = "needs a CUDA device: torch.cuda.is_available() is False on this machine"


def pytest_collection_modifyitems(config, items):
    """Tests marked `cuda` are skipped, with the reason, where CUDA is not available."""
    if torch.cuda.is_available():
        return
    for item in items:
        if item.get_closest_marker("cuda") is not None:
            item.add_marker(pytest.mark.skip(reason=NO_CUDA_REASON))


@pytest.fixture(params=["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def device(request) -> torch.device:
    """Each test using this fixture runs on the CPU and on CUDA (the CUDA run is a `cuda` test: skipped,
    and reported as such, without a CUDA device)."""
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
