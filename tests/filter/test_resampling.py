"""Systematic resampling (offspring counts), ESS and the post-resampling jitter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.filter import apply_jitter, effective_sample_size, systematic_resample
from bevpf_core.geometry import se2

F64 = torch.float64


def counts_of(indices: torch.Tensor, n: int) -> np.ndarray:
    return torch.bincount(indices, minlength=n).numpy()


@pytest.mark.parametrize("concentration", [0.05, 0.5, 5.0])
@pytest.mark.parametrize("n", [1, 7, 128, 1000])
def test_each_offspring_count_is_floor_or_ceil_of_n_w(n, concentration):
    rng = np.random.default_rng(n)
    g = torch.Generator().manual_seed(n)
    for _ in range(30):
        w = rng.dirichlet(np.full(n, concentration))
        w[rng.random(n) < 0.2] = 0.0  # some zero weights (log-weight -inf)
        if w.sum() == 0:
            w[0] = 1.0
        log_w = torch.log(torch.from_numpy(w / w.sum()))
        idx = systematic_resample(log_w, g)
        assert idx.shape == (n,) and idx.dtype == torch.int64
        assert bool((idx[1:] >= idx[:-1]).all())  # non-decreasing
        expected = n * torch.softmax(log_w, 0).numpy()
        counts = counts_of(idx, n)
        assert counts.sum() == n
        # 1e-9 absorbs rounding when n·w_i is an integer.
        assert np.all(counts >= np.floor(expected - 1e-9)), (counts, expected)
        assert np.all(counts <= np.ceil(expected + 1e-9)), (counts, expected)
        assert np.all(counts[w == 0] == 0)


def test_uniform_weights_keep_every_particle_once():
    idx = systematic_resample(torch.zeros(64), torch.Generator().manual_seed(0))
    assert idx.tolist() == list(range(64))


def test_unnormalised_log_weights_and_other_sample_counts():
    log_w = torch.tensor([0.0, math.log(3.0), -math.inf, math.log(4.0)]) + 17.0
    idx = systematic_resample(log_w, torch.Generator().manual_seed(1), num_samples=16)
    assert counts_of(idx, 4).tolist() == [2, 6, 0, 8]  # 16 · (1, 3, 0, 4) / 8, all integers


def test_mean_offspring_count_is_n_w_across_seeds():
    n, seeds = 50, 2000
    rng = np.random.default_rng(7)
    w = rng.dirichlet(np.full(n, 0.7))
    log_w = torch.log(torch.from_numpy(w))
    expected = n * torch.softmax(log_w, 0).numpy()
    total = np.zeros(n)
    for seed in range(seeds):
        total += counts_of(systematic_resample(log_w, torch.Generator().manual_seed(seed)), n)
    mean = total / seeds
    # Each count is floor or ceil of n·w_i: a Bernoulli on the fractional part f_i, variance f(1−f).
    frac = expected - np.floor(expected)
    std_of_mean = np.sqrt(frac * (1 - frac) / seeds)
    z = np.abs(mean - expected) / (std_of_mean + 1e-12)
    assert np.all(np.abs(mean - expected) <= 5 * std_of_mean + 1e-9), z.max()


def test_resampling_is_reproducible_from_the_generator():
    log_w = torch.log(torch.rand(100, generator=torch.Generator().manual_seed(0)))
    a = systematic_resample(log_w, torch.Generator().manual_seed(5))
    b = systematic_resample(log_w, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(N,\)"):
        systematic_resample(torch.zeros(3, 2), torch.Generator())
    with pytest.raises(ValueError, match="no finite total"):
        systematic_resample(torch.full((4,), -math.inf), torch.Generator())


def test_effective_sample_size():
    w = torch.tensor([0.5, 0.25, 0.125, 0.125], dtype=F64)
    assert float(effective_sample_size(torch.log(w))) == pytest.approx(1 / float((w**2).sum()))
    # Scale-free: unnormalised log-weights give the same ESS.
    assert float(effective_sample_size(torch.log(w) + 40.0)) == pytest.approx(1 / float((w**2).sum()))
    assert float(effective_sample_size(torch.tensor([0.0, -math.inf, -math.inf]))) == pytest.approx(1.0)


def test_jitter_noise_has_the_requested_spread():
    n = 20_000
    base = torch.tensor([5.0, -3.0, 2.0], dtype=F64)
    poses = base.expand(n, 3).clone()
    sigma = torch.tensor([0.1, 0.2, 0.05], dtype=F64)
    jittered = apply_jitter(poses, sigma, torch.Generator().manual_seed(0))
    delta = se2.log(se2.relative(base, jittered))  # the tangent noise, in the particle's own frame
    tol = 5 * sigma / math.sqrt(2 * n)
    assert bool(((delta.std(0) - sigma).abs() < tol).all()), delta.std(0)
    assert bool((delta.mean(0).abs() < 5 * sigma / math.sqrt(n)).all())
    unchanged = apply_jitter(poses, torch.zeros(3, dtype=F64), torch.Generator().manual_seed(0))
    assert torch.equal(unchanged, poses)
