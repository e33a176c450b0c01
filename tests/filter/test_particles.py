"""ParticleSet: Gaussian initialisation, weights, ESS, estimate and covariance (wrapped headings)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.filter import ParticleSet
from bevpf_core.geometry import se2

F64 = torch.float64


def make_set(poses, weights) -> ParticleSet:
    w = torch.as_tensor(weights, dtype=F64)
    return ParticleSet(torch.as_tensor(poses, dtype=F64), torch.log(w / w.sum()))


def test_gaussian_moments_match_the_request():
    n = 20_000
    mean = torch.tensor([10.0, -5.0, 0.3], dtype=F64)
    sigma = torch.tensor([3.0, 1.5, 0.2], dtype=F64)
    ps = ParticleSet.gaussian(mean, sigma, n, torch.Generator().manual_seed(0), timestamp_s=12.5)
    assert ps.poses.shape == (n, 3) and ps.poses.dtype == F64 and ps.timestamp_s == 12.5
    torch.testing.assert_close(ps.weights.sum(), torch.tensor(1.0, dtype=F64))
    assert ps.ess == pytest.approx(n, rel=1e-9)
    # Mean within 5 standard errors, std within 5 standard errors of a Gaussian's std (σ/√(2n)).
    emp_mean = ps.poses.mean(0)
    emp_std = ps.poses.std(0)
    assert bool(((emp_mean - mean).abs() < 5 * sigma / math.sqrt(n)).all()), emp_mean
    assert bool(((emp_std - sigma).abs() < 5 * sigma / math.sqrt(2 * n)).all()), emp_std


def test_gaussian_wraps_headings_and_is_reproducible():
    def draw(seed):
        return ParticleSet.gaussian([0.0, 0.0, 3.1], [1.0, 1.0, 0.5], 1000, torch.Generator().manual_seed(seed))

    a, b, c = draw(1), draw(1), draw(2)
    assert a.poses.dtype == torch.float32
    assert bool((a.poses[:, 2] >= -math.pi).all()) and bool((a.poses[:, 2] < math.pi).all())
    assert bool((a.poses[:, 2] < 0).any())  # some crossed +π and were wrapped
    assert torch.equal(a.poses, b.poses)
    assert not torch.equal(a.poses, c.poses)


def test_gaussian_rejects_bad_arguments():
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="positive"):
        ParticleSet.gaussian([0, 0, 0], [1, 1, 1], 0, g)
    with pytest.raises(ValueError, match="shape"):
        ParticleSet.gaussian([0, 0], [1, 1, 1], 5, g)
    with pytest.raises(ValueError, match="non-negative"):
        ParticleSet.gaussian([0, 0, 0], [1, -1, 1], 5, g)


def test_construction_validates_shapes():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ParticleSet(torch.zeros(5, 2), torch.zeros(5))
    with pytest.raises(ValueError, match="log_weights"):
        ParticleSet(torch.zeros(5, 3), torch.zeros(4))


def test_ess_bounds_and_value():
    assert make_set(torch.zeros(4, 3), [1, 1, 1, 1]).ess == pytest.approx(4.0)
    assert make_set(torch.zeros(4, 3), [1, 0, 0, 0]).ess == pytest.approx(1.0)
    w = np.array([0.5, 0.25, 0.125, 0.125])
    assert make_set(torch.zeros(4, 3), w).ess == pytest.approx(1.0 / np.sum(w**2))


def test_estimate_is_the_weighted_mean():
    poses = [[0.0, 0.0, 0.1], [10.0, 4.0, 0.3]]
    est = make_set(poses, [3, 1]).estimate()
    torch.testing.assert_close(est[:2], torch.tensor([2.5, 1.0], dtype=F64))
    expected_theta = math.atan2(
        0.75 * math.sin(0.1) + 0.25 * math.sin(0.3), 0.75 * math.cos(0.1) + 0.25 * math.cos(0.3)
    )
    assert float(est[2]) == pytest.approx(expected_theta, abs=1e-12)


def test_estimate_and_covariance_with_headings_near_pi():
    # Half the particles just below +π, half just above −π: the same direction, 0.02 rad apart.
    theta = torch.tensor([math.pi - 0.01, -math.pi + 0.01] * 50, dtype=F64)
    poses = torch.stack([torch.zeros(100, dtype=F64), torch.zeros(100, dtype=F64), theta], dim=1)
    ps = make_set(poses, torch.ones(100))
    est = ps.estimate()
    assert float(se2.wrap_angle(est[2] - math.pi).abs()) < 1e-9  # a naive mean would give 0
    assert -math.pi <= float(est[2]) < math.pi
    cov = ps.covariance()
    assert float(cov[2, 2]) == pytest.approx(1e-4, rel=1e-6)  # wrapped residuals of ±0.01
    # Unequal weights pull the mean towards the heavier side, across the wrap.
    ps2 = make_set(poses[:2], [3, 1])
    assert float(se2.wrap_angle(ps2.estimate()[2] - (math.pi - 0.005))) == pytest.approx(0.0, abs=1e-4)


def test_covariance_matches_numpy_weighted_covariance():
    g = torch.Generator().manual_seed(3)
    poses = torch.randn(500, 3, generator=g, dtype=F64) * torch.tensor([2.0, 1.0, 0.3], dtype=F64)
    weights = torch.rand(500, generator=g, dtype=F64)
    ps = make_set(poses, weights)
    w = (weights / weights.sum()).numpy()
    p = poses.numpy()
    mean = ps.estimate().numpy()
    r = p - mean
    expected = (r * w[:, None]).T @ r
    np.testing.assert_allclose(ps.covariance().numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(mean[:2], w @ p[:, :2], atol=1e-12)
    assert ps.covariance().shape == (3, 3)


def test_to_device_keeps_values(device):
    ps = ParticleSet.gaussian([1.0, 2.0, 0.5], [1.0, 1.0, 0.1], 16, torch.Generator().manual_seed(0), 3.0)
    moved = ps.to(device)
    assert moved.poses.device.type == device.type and moved.log_weights.device.type == device.type
    assert torch.equal(moved.poses.cpu(), ps.poses) and moved.timestamp_s == 3.0
    # A CPU generator gives the same particles on every device.
    on_device = ParticleSet.gaussian(
        [1.0, 2.0, 0.5], [1.0, 1.0, 0.1], 16, torch.Generator().manual_seed(0), 3.0, device=device
    )
    torch.testing.assert_close(on_device.poses.cpu(), ps.poses)
