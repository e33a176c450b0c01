"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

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
