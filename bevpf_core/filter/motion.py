"""The motion model: propagate particles by an odometry increment with noise in se(2).

`x_t = x_{t-1} ⊕ (u_t ⊕ Exp(δ))`, `δ ~ N(0, diag(σ²))` (paper Eq. 2; docs/conventions.md, "SE(2)").
Two rules for σ, per axis (x, y, θ), selected by `FilterConfig.motion_noise` (docs/design.md §3.1):

- ``"paper"``: `σ = frac · |u_t|`.
- ``"authors"`` (the released code): `σ = frac · |u_t| · (1 + CV)`, where CV is the coefficient of
  variation of the last `motion_cv_window` increments including `u_t`,
  `CV = std(u) / (mean(|u|) + 1e-6)` (population std, per axis), used once at least two increments
  are known.

Both are then raised to `motion_noise_floor`, so that a stationary robot's cloud keeps some spread.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bevpf_core.config.schema import FilterConfig
from bevpf_core.geometry import se2

__all__ = ["motion_noise_sigma", "push_motion", "sample_motion"]

_CV_EPS = 1e-6  # the released code's guard against a zero mean motion


def push_motion(recent_motions: Tensor, u: Tensor, window: int) -> Tensor:
    """Appends an increment to the window of recent motions.

    Args:
        recent_motions: (K, 3) the previous increments, oldest first (K ≤ window).
        u: (3,) the new increment.
        window: the window length.

    Returns:
        (min(K + 1, window), 3) the last `window` increments, oldest first.
    """
    return torch.cat([recent_motions, u[None].to(recent_motions)], dim=0)[-window:]


def motion_noise_sigma(u: Tensor, recent_motions: Tensor, config: FilterConfig) -> Tensor:
    """The per-axis standard deviation of the prediction noise δ for one increment.

    Args:
        u: (3,) the odometry increment `u_t` (m, m, rad).
        recent_motions: (K, 3) the last increments *including* `u_t` as the last row (see
            `push_motion`); only used by the ``"authors"`` rule.
        config: `motion_noise`, `motion_noise_frac`, `motion_noise_floor`.

    Returns:
        (3,) σ in u's dtype and device.
    """
    frac = torch.as_tensor(config.motion_noise_frac, dtype=u.dtype, device=u.device)
    floor = torch.as_tensor(config.motion_noise_floor, dtype=u.dtype, device=u.device)
    sigma = frac * u.abs()
    if config.motion_noise == "authors" and recent_motions.shape[0] >= 2:
        mean_abs = recent_motions.abs().mean(dim=0)
        std = recent_motions.std(dim=0, correction=0)
        sigma = sigma * (1.0 + std / (mean_abs + _CV_EPS))
    return torch.maximum(sigma, floor)


def sample_motion(poses: Tensor, u: Tensor, sigma: Tensor, generator: torch.Generator) -> Tensor:
    """Propagates every particle by `u ⊕ Exp(δ)` with its own noise draw.

    Args:
        poses: (N, 3) particle poses `x_{t-1}` in the map-local frame.
        u: (3,) odometry increment `u_t` (robot frame at t-1).
        sigma: (3,) noise standard deviations of δ (m, m, rad).
        generator: noise is drawn on `generator.device` and moved to the poses' device.

    Returns:
        (N, 3) poses `x_t`.
    """
    noise = torch.randn(poses.shape, generator=generator, device=generator.device, dtype=poses.dtype)
    delta = noise.to(poses.device) * sigma  # (N, 3) tangent vectors
    return se2.compose(poses, se2.compose(u.to(poses)[None], se2.exp(delta)))
