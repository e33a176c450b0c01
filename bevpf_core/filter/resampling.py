"""Resampling schemes as plain functions `log_weights -> indices`, and the post-resampling jitter."""

from __future__ import annotations

import torch
from torch import Tensor

from bevpf_core.geometry import se2

__all__ = ["apply_jitter", "effective_sample_size", "systematic_resample"]


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """`ESS = (Σ w)² / Σ w²` of (possibly unnormalised) log-weights.

    Args:
        log_weights: (..., N) log-weights.

    Returns:
        (...) ESS ∈ [1, N].
    """
    return torch.exp(2.0 * torch.logsumexp(log_weights, dim=-1) - torch.logsumexp(2.0 * log_weights, dim=-1))


def systematic_resample(
    log_weights: Tensor, generator: torch.Generator, num_samples: int | None = None
) -> Tensor:
    """Systematic (low-variance) resampling: one uniform offset, M evenly spaced pointers.

    Pointer j sits at `(r + j) / M`, `r ~ U[0, 1)`, and selects the particle whose cumulative-weight
    interval contains it. Each particle i is therefore drawn either `floor(M w_i)` or `ceil(M w_i)`
    times, with expectation `M w_i`.

    Args:
        log_weights: (N,) log-weights (normalised or not; `-inf` = never drawn).
        generator: draws the offset r on `generator.device`.
        num_samples: M, default N.

    Returns:
        (M,) int64 indices into the particles, non-decreasing, on `log_weights`' device.

    Raises:
        ValueError: the weights do not have a finite positive total.
    """
    if log_weights.ndim != 1 or log_weights.shape[0] == 0:
        raise ValueError(f"log_weights must have shape (N,) with N > 0, got {tuple(log_weights.shape)}")
    n = log_weights.shape[0]
    m = n if num_samples is None else int(num_samples)
    if not bool(torch.isfinite(torch.logsumexp(log_weights, dim=0))):
        raise ValueError("systematic_resample: the log-weights have no finite total (all -inf, NaN or +inf)")
    # float64 cumulative sums keep the interval boundaries exact to ~1e-16 even for large N.
    weights = torch.softmax(log_weights.to(torch.float64), dim=0)
    cdf = torch.cumsum(weights, dim=0)
    offset = torch.rand((), generator=generator, device=generator.device, dtype=torch.float64)
    pointers = (offset.to(log_weights.device) + torch.arange(m, dtype=torch.float64, device=log_weights.device)) / m
    indices = torch.searchsorted(cdf, pointers, right=True)
    # A pointer can only pass cdf[-1] through rounding (cdf[-1] = 1 − O(eps)): it belongs to the last
    # particle with non-zero weight.
    positions = torch.arange(n, device=log_weights.device)
    last_nonzero = torch.where(weights > 0, positions, torch.zeros_like(positions)).max()
    return torch.minimum(indices, last_nonzero)


def apply_jitter(poses: Tensor, sigma: Tensor, generator: torch.Generator) -> Tensor:
    """Perturbs poses in their own frame: `x ⊕ Exp(δ)`, `δ ~ N(0, diag(σ²))`.

    Args:
        poses: (N, 3) poses.
        sigma: (3,) jitter standard deviations (m, m, rad); zeros leave the poses unchanged.
        generator: noise is drawn on `generator.device` and moved to the poses' device.

    Returns:
        (N, 3) jittered poses.
    """
    noise = torch.randn(poses.shape, generator=generator, device=generator.device, dtype=poses.dtype)
    return se2.compose(poses, se2.exp(noise.to(poses.device) * sigma.to(poses)))
