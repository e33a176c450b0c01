"""What the filter needs from an observation model, and the uncertainty attenuation α(σ²).

The filter turns a raw score `s` into a log-likelihood `α(σ̄²) · s / τ_s` (paper Eq. 4–5), where σ̄² is
an exponential moving average of the frame uncertainty σ² the model reports. A model whose scores
are already log-likelihoods (such as the simulation's range–bearing model) is used with `τ_s = 1` and
`uncertainty() = None`, which makes the update the exact Bayes rule.
"""

from __future__ import annotations

from typing import Protocol, TypeVar, runtime_checkable

from torch import Tensor

__all__ = ["ObservationModel", "attenuation", "ema_update"]

ObservationT = TypeVar("ObservationT", contravariant=True)


@runtime_checkable
class ObservationModel(Protocol[ObservationT]):
    """Scores particle poses against one observation.

    Implementations must be batched over particles and must not change the poses they are given.
    """

    def log_likelihood(self, poses: Tensor, observation: ObservationT) -> Tensor:
        """The raw score `s` of each pose, before the filter's α and τ_s.

        Args:
            poses: (N, 3) predicted particle poses `(x, y, θ)` in the map-local frame.
            observation: one frame's observation.

        Returns:
            (N,) scores on the poses' device (higher is more likely; `-inf` = impossible; `NaN`
            is treated by the filter as `-inf` and reported).
        """
        ...

    def uncertainty(self, observation: ObservationT) -> float | None:
        """The frame-level uncertainty σ² of the observation, or None for no attenuation."""
        ...


def ema_update(sigma2_ema: float, sigma2: float, rate: float) -> float:
    """One step of the σ² moving average: `σ̄² ← σ̄² + rate · (σ² − σ̄²)`."""
    return sigma2_ema + rate * (sigma2 - sigma2_ema)


def attenuation(sigma2: float, tau_alpha: float, gamma: float) -> float:
    """The likelihood attenuation `α = 1 / (1 + (σ²/τ_α)^γ)` ∈ (0, 1] (1 at σ² = 0)."""
    return 1.0 / (1.0 + (max(sigma2, 0.0) / tau_alpha) ** gamma)
