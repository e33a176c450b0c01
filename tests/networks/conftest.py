"""Fixtures of the network tests."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
import torch

from bevpf_core.localization.module_bench import cpu_tensor_peak_bytes as peak_cpu_bytes
from bevpf_core.networks.patch_sampler import feature_transform


@pytest.fixture
def seeded():
    """Seed the global generator that `nn.Module` initialisation draws from, then restore its state.

    Module constructors (torch, timm) take no generator; this keeps their weights reproducible
    without leaking the seed into other tests.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


def scoring_inputs(
    num_particles: int, *, bev_cells: int = 224, feature_dim: int = 32, feature_px: int = 192, seed: int = 0
):
    """Random inputs of `score_poses` at the paper's size (224² BEV, D = 32, 768² crop → 192² features)."""
    gen = torch.Generator().manual_seed(seed)
    res = 0.3
    half = feature_px * 4 * res / 2
    T_local_crop = torch.tensor([[res, 0.0, -half], [0.0, -res, half], [0.0, 0.0, 1.0]])
    poses = torch.cat(
        [
            10 * torch.randn(1, num_particles, 2, generator=gen),
            math.pi * torch.rand(1, num_particles, 1, generator=gen),
        ],
        -1,
    )
    return dict(
        G=torch.randn(1, feature_dim, bev_cells, bev_cells, generator=gen),
        C_logits=torch.randn(1, 1, bev_cells, bev_cells, generator=gen),
        valid=torch.rand(1, 1, bev_cells, bev_cells, generator=gen) > 0.3,
        F_aerial=torch.randn(1, feature_dim, feature_px, feature_px, generator=gen),
        poses_local=poses,
        T_local_feat=feature_transform(T_local_crop)[None],
        res_m_per_px=torch.tensor([res]),
    )


@pytest.fixture(name="peak_cpu_bytes")
def _peak_cpu_bytes_fixture() -> Callable[[Callable[[], Any]], tuple[Any, int]]:
    """`peak_cpu_bytes(fn) -> (result, peak bytes)`."""
    return peak_cpu_bytes


@pytest.fixture(name="scoring_inputs")
def _scoring_inputs_fixture():
    """`scoring_inputs(num_particles) -> score_poses kwargs` at the paper's size."""
    return scoring_inputs
