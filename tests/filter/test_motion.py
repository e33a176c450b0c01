"""The motion model: σ per the 'paper' and 'authors' rules, and the sampled noise against σ."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.config import FilterConfig
from bevpf_core.filter import ParticleFilter, ParticleSet, motion_noise_sigma, push_motion, sample_motion
from bevpf_core.geometry import se2

F64 = torch.float64
MOTIONS = [
    [1.0, 0.05, 0.02], [1.4, -0.02, 0.1], [0.6, 0.0, -0.05], [1.1, 0.1, 0.0], [0.9, 0.03, 0.08], [1.2, -0.1, 0.04]
]


def authors_sigma_reference(history: np.ndarray, frac: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The released code's rule, written out in numpy (its `MotionModel.__call__`)."""
    sigma = frac * np.abs(history[-1])
    if len(history) >= 2:
        cv = np.std(history, axis=0) / (np.mean(np.abs(history), axis=0) + 1e-6)
        sigma = sigma * (1.0 + cv)
    return np.maximum(sigma, floor)


def test_paper_sigma_is_frac_of_motion_with_floor():
    cfg = FilterConfig(motion_noise="paper", motion_noise_frac=(0.1, 0.2, 0.3), motion_noise_floor=(0.01, 0.01, 0.002))
    u = torch.tensor([2.0, 0.01, -0.5], dtype=F64)
    sigma = motion_noise_sigma(u, u[None], cfg)
    torch.testing.assert_close(sigma, torch.tensor([0.2, 0.01, 0.15], dtype=F64))  # y hits the floor
    torch.testing.assert_close(motion_noise_sigma(torch.zeros(3, dtype=F64), torch.zeros(1, 3, dtype=F64), cfg),
                               torch.tensor([0.01, 0.01, 0.002], dtype=F64))


def test_authors_sigma_matches_the_reference_over_a_window():
    cfg = FilterConfig(motion_noise="authors", motion_cv_window=5)
    frac, floor = np.array(cfg.motion_noise_frac), np.array(cfg.motion_noise_floor)
    recent = torch.zeros(0, 3, dtype=F64)
    for k, m in enumerate(MOTIONS):
        u = torch.tensor(m, dtype=F64)
        recent = push_motion(recent, u, cfg.motion_cv_window)
        assert recent.shape[0] == min(k + 1, 5)
        expected = authors_sigma_reference(np.array(MOTIONS[max(0, k - 4) : k + 1]), frac, floor)
        np.testing.assert_allclose(motion_noise_sigma(u, recent, cfg).numpy(), expected, rtol=1e-12)


def test_sample_motion_noise_matches_sigma():
    n = 20_000
    start = torch.tensor([3.0, 4.0, 2.5], dtype=F64)
    poses = start.expand(n, 3).clone()
    u = torch.tensor([1.0, 0.2, 0.1], dtype=F64)
    sigma = torch.tensor([0.1, 0.05, 0.02], dtype=F64)
    moved = sample_motion(poses, u, sigma, torch.Generator().manual_seed(0))
    # x_t = x ⊕ (u ⊕ Exp(δ))  ⇒  δ = Log((x ⊕ u)⁻¹ ⊕ x_t).
    delta = se2.log(se2.relative(se2.compose(start, u), moved))
    assert bool(((delta.std(0) - sigma).abs() < 5 * sigma / math.sqrt(2 * n)).all()), delta.std(0)
    assert bool((delta.mean(0).abs() < 5 * sigma / math.sqrt(n)).all())


def _predict_noise(cfg: FilterConfig, history: list[list[float]], n: int) -> tuple[torch.Tensor, ...]:
    """Steps the filter through `history` (predict only), then measures the last step's noise."""
    pf = ParticleFilter(cfg, dtype=F64)
    g = torch.Generator().manual_seed(11)
    start = torch.tensor([10.0, -2.0, -3.0], dtype=F64)
    state = pf.init(start, g, sigma=[0.0, 0.0, 0.0])
    for m in history[:-1]:
        state, _ = pf.step(state, torch.tensor(m, dtype=F64), None, g)
    # Reset the cloud to a point to isolate the last step's noise; the motion history is kept.
    point = ParticleSet(start.expand(n, 3).clone(), torch.full((n,), -math.log(n), dtype=F64))
    state = type(state)(particles=point, sigma2_ema=state.sigma2_ema, recent_motions=state.recent_motions,
                        step_count=state.step_count)
    u = torch.tensor(history[-1], dtype=F64)
    state, info = pf.step(state, u, None, g)
    delta = se2.log(se2.relative(se2.compose(start, u), state.particles.poses))
    return delta, info.motion_sigma, u


@pytest.mark.parametrize("variant", ["paper", "authors"])
def test_filter_prediction_noise_follows_the_configured_rule(variant):
    n = 20_000
    cfg = FilterConfig(num_particles=n, motion_noise=variant, ess_threshold_frac=0.0)
    delta, sigma_reported, u = _predict_noise(cfg, MOTIONS, n)
    frac, floor = np.array(cfg.motion_noise_frac), np.array(cfg.motion_noise_floor)
    if variant == "paper":
        expected = np.maximum(frac * np.abs(u.numpy()), floor)
    else:
        expected = authors_sigma_reference(np.array(MOTIONS[-5:]), frac, floor)
    np.testing.assert_allclose(sigma_reported.numpy(), expected, rtol=1e-12)
    emp = delta.std(0).numpy()
    assert np.all(np.abs(emp - expected) < 5 * expected / math.sqrt(2 * n)), (emp, expected)
    if variant == "authors":  # the CV term makes the authors' noise strictly larger here
        assert np.all(expected > np.maximum(frac * np.abs(u.numpy()), floor))
