"""`ParticleSet`: an immutable, batched set of weighted SE(2) pose hypotheses."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from bevpf_core.geometry import se2

__all__ = ["ParticleSet", "normalize_log_weights"]


def normalize_log_weights(log_weights: Tensor) -> Tensor:
    """Shifts log-weights so that `logsumexp = 0` (the weights sum to one).

    Args:
        log_weights: (N,) unnormalised log-weights; `-inf` entries are zero weights.

    Returns:
        (N,) normalised log-weights (all `NaN` if every entry is `-inf`: callers check first).
    """
    return log_weights - torch.logsumexp(log_weights, dim=-1, keepdim=True)


@dataclass(frozen=True)
class ParticleSet:
    """N weighted pose hypotheses.

    Attributes:
        poses: (N, 3) `T_map_robot` hypotheses `(x, y, θ)` in the map-local frame (metres relative
            to the map origin, θ in `[-π, π)`), floating dtype.
        log_weights: (N,) normalised log-weights (`logsumexp = 0`), same device as `poses`;
            `-inf` is a zero weight.
        timestamp_s: the time the set refers to (seconds, the log's clock).

    Convention:
        The set is never mutated: operations return new sets (`dataclasses.replace`). Headings are
        averaged on the circle; positions linearly (the map-local frame keeps them small).
    """

    poses: Tensor
    log_weights: Tensor
    timestamp_s: float = 0.0

    def __post_init__(self) -> None:
        if self.poses.ndim != 2 or self.poses.shape[1] != 3:
            raise ValueError(f"ParticleSet.poses must have shape (N, 3), got {tuple(self.poses.shape)}")
        if not self.poses.dtype.is_floating_point:
            raise TypeError(f"ParticleSet.poses must be a floating tensor, got {self.poses.dtype}")
        if self.log_weights.shape != self.poses.shape[:1]:
            raise ValueError(
                f"ParticleSet.log_weights must have shape ({self.poses.shape[0]},) to match poses, "
                f"got {tuple(self.log_weights.shape)}"
            )
        if self.log_weights.device != self.poses.device:
            raise ValueError(
                f"ParticleSet.log_weights is on {self.log_weights.device} but poses on {self.poses.device}"
            )

    @classmethod
    def gaussian(
        cls,
        mean: Tensor | Sequence[float],
        sigma: Tensor | Sequence[float],
        n: int,
        generator: torch.Generator,
        timestamp_s: float = 0.0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> ParticleSet:
        """Equally weighted particles drawn from a Gaussian around a pose.

        Args:
            mean: (3,) centre pose `(x, y, θ)` in the map-local frame.
            sigma: (3,) standard deviations `(σ_x m, σ_y m, σ_θ rad)` along the map axes.
            n: number of particles.
            generator: the source of randomness. Samples are drawn on `generator.device` and moved
                to `device`, so a CPU generator gives the same particles on every device.
            timestamp_s: timestamp of the set.
            device: where the set lives; default: `mean`'s device if it is a tensor, else the CPU.
            dtype: default: `mean`'s dtype if it is a floating tensor, else float32.

        Returns:
            A set with `poses = mean + sigma · ε` (heading wrapped), `ε ~ N(0, I)`, uniform weights.
        """
        if n <= 0:
            raise ValueError(f"number of particles must be positive, got {n}")
        if isinstance(mean, Tensor):
            device = mean.device if device is None else device
            dtype = (mean.dtype if mean.dtype.is_floating_point else torch.float32) if dtype is None else dtype
        dtype = torch.float32 if dtype is None else dtype
        mean_t = torch.as_tensor(mean, dtype=dtype, device=device)
        sigma_t = torch.as_tensor(sigma, dtype=dtype, device=device)
        if mean_t.shape != (3,) or sigma_t.shape != (3,):
            raise ValueError(
                f"mean and sigma must have shape (3,), got {tuple(mean_t.shape)} and {tuple(sigma_t.shape)}"
            )
        if bool((sigma_t < 0).any()):
            raise ValueError(f"sigma must be non-negative, got {sigma_t.tolist()}")
        eps = torch.randn(n, 3, generator=generator, device=generator.device, dtype=dtype).to(mean_t.device)
        poses = mean_t + sigma_t * eps
        poses = torch.cat([poses[:, :2], se2.wrap_angle(poses[:, 2:])], dim=1)
        log_weights = torch.full((n,), -math.log(n), dtype=dtype, device=mean_t.device)
        return cls(poses=poses, log_weights=log_weights, timestamp_s=float(timestamp_s))

    @property
    def num_particles(self) -> int:
        """N."""
        return self.poses.shape[0]

    @property
    def device(self) -> torch.device:
        return self.poses.device

    @property
    def weights(self) -> Tensor:
        """(N,) weights `exp(log_weights)`, summing to one."""
        return torch.exp(self.log_weights)

    @property
    def ess(self) -> float:
        """Effective sample size `1 / Σ w²` ∈ [1, N] (computed in the log domain)."""
        return float(torch.exp(-torch.logsumexp(2.0 * self.log_weights, dim=0)))

    def estimate(self) -> Tensor:
        """The weighted mean pose.

        Returns:
            (3,) `(Σ w x, Σ w y, atan2(Σ w sin θ, Σ w cos θ))` (circular mean of the headings; 0 if
            the headings cancel exactly).
        """
        w = self.weights
        xy = w @ self.poses[:, :2]  # (2,)
        s = w @ torch.sin(self.poses[:, 2])
        c = w @ torch.cos(self.poses[:, 2])
        return torch.cat([xy, se2.wrap_angle(torch.atan2(s, c))[None]])

    def covariance(self, mean: Tensor | None = None) -> Tensor:
        """The weighted covariance of the poses around a mean.

        Args:
            mean: (3,) the pose to take residuals from; default `estimate()`.

        Returns:
            (3, 3) `Σ w r rᵀ` with `r = (x − x̄, y − ȳ, wrap(θ − θ̄))` (m², m·rad, rad²). Residual
            headings are wrapped, so a cloud straddling ±π has a small heading variance.
        """
        mean = self.estimate() if mean is None else mean
        residuals = self.poses - mean
        residuals = torch.cat([residuals[:, :2], se2.wrap_angle(residuals[:, 2:])], dim=1)  # (N, 3)
        return (residuals * self.weights[:, None]).T @ residuals

    def to(self, device: torch.device | str) -> ParticleSet:
        """The same set on another device."""
        return ParticleSet(self.poses.to(device), self.log_weights.to(device), self.timestamp_s)
