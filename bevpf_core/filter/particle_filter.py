"""The particle filter: one `step(state, odometry, observation, generator)` = predict, update, resample.

The step is a pure function of its inputs (it touches no files, sockets or GUI and uses only the
generator it is given): restoring an earlier `FilterState` and the generator's state
(`generator.get_state()` / `set_state()`) reproduces a run exactly, which is how the console steps back.

Order within a step (as in the authors' code):
1. **predict** with the odometry increment `u_t` (skipped when it is None),
2. **update** the log-weights with the observation (skipped when it is None):
   `log w += α(σ̄²) · s / τ_s`, then normalised with logsumexp,
3. **resample** (systematic) when `ESS < ess_threshold_frac · N`, then jitter.

`StepInfo.estimate` / `.covariance` describe the posterior *before* resampling (resampling and jitter
only add Monte-Carlo noise to the same distribution).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from bevpf_core.config.schema import FilterConfig
from bevpf_core.filter.motion import motion_noise_sigma, push_motion, sample_motion
from bevpf_core.filter.observation import ObservationModel, attenuation, ema_update
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.filter.resampling import apply_jitter, effective_sample_size, systematic_resample

__all__ = ["FilterState", "LikelihoodUpdate", "ParticleFilter", "StepInfo", "apply_log_likelihood"]


@dataclass(frozen=True)
class FilterState:
    """Everything the filter carries from one step to the next.

    Attributes:
        particles: the weighted particle set (poses in the map-local frame).
        sigma2_ema: the smoothed frame uncertainty σ̄² (starts at `FilterConfig.sigma_ema_init`).
        recent_motions: (K, 3) the last K ≤ `motion_cv_window` odometry increments, oldest first,
            on the particles' device (used by the ``"authors"`` motion-noise rule).
        step_count: number of steps taken since initialisation.
    """

    particles: ParticleSet
    sigma2_ema: float
    recent_motions: Tensor
    step_count: int = 0

    def to(self, device: torch.device | str) -> FilterState:
        """The same state on another device."""
        return replace(self, particles=self.particles.to(device), recent_motions=self.recent_motions.to(device))


@dataclass(frozen=True)
class StepInfo:
    """What happened in one step (host values, for logs and the console).

    Attributes:
        step: the state's `step_count` after this step.
        timestamp_s: the timestamp of the new state.
        predicted: the odometry increment was applied.
        updated: the observation changed the weights.
        ess: effective sample size after the update, before resampling.
        ess_threshold: `ess_threshold_frac · N`; resampling happens iff `ess < ess_threshold`.
        resampled: the particles were resampled (and jittered) this step.
        alpha: the attenuation α used (1.0 when attenuation is off or the model reports no σ²), or
            None when no observation was applied.
        sigma2: the frame uncertainty σ² the model reported, or None.
        sigma2_ema: the smoothed σ̄² after this step.
        motion_sigma: (3,) the prediction-noise std (m, m, rad), or None without odometry.
        estimate: (3,) float64 CPU weighted-mean pose (map-local), posterior before resampling.
        covariance: (3, 3) float64 CPU covariance around `estimate` (headings wrapped).
        num_invalid: scores that were NaN or +inf (treated as -inf).
        score_max, score_mean: the best and the mean finite raw score s of the particles this step (NaN
            without an observation or finite score): what the lost-track monitor and the health judge.
        degenerate: something was wrong with the observation (see `reason`); the filter stayed
            finite by treating invalid scores as -inf or by ignoring the observation.
        reason: a human-readable explanation when `degenerate`, else "".
    """

    step: int
    timestamp_s: float
    predicted: bool
    updated: bool
    ess: float
    ess_threshold: float
    resampled: bool
    alpha: float | None
    sigma2: float | None
    sigma2_ema: float
    motion_sigma: Tensor | None
    estimate: Tensor
    covariance: Tensor
    num_invalid: int = 0
    score_max: float = math.nan
    score_mean: float = math.nan
    degenerate: bool = False
    reason: str = ""


@dataclass(frozen=True)
class LikelihoodUpdate:
    """The result of `apply_log_likelihood`.

    Attributes:
        log_weights: (N,) normalised posterior log-weights (the prior's when `applied` is False).
        applied: False when no particle with prior weight had a valid likelihood.
        num_invalid: entries of the scores that were NaN or +inf.
    """

    log_weights: Tensor
    applied: bool
    num_invalid: int


def apply_log_likelihood(log_weights: Tensor, scores: Tensor, scale: float) -> LikelihoodUpdate:
    """Bayes' rule in the log domain, robust to invalid scores.

    Args:
        log_weights: (N,) normalised prior log-weights.
        scores: (N,) raw scores s; NaN and +inf are invalid and treated as -inf.
        scale: the factor `α / τ_s` applied to the scores.

    Returns:
        `log_weights + scale · s`, normalised; if that leaves no finite weight, the prior unchanged
        with `applied=False`.
    """
    invalid = torch.isnan(scores) | (scores == math.inf)
    num_invalid = int(invalid.sum())
    scores = torch.where(invalid, torch.full_like(scores, -math.inf), scores)
    posterior = log_weights + scale * scores
    total = torch.logsumexp(posterior, dim=0)
    if not bool(torch.isfinite(total)):
        return LikelihoodUpdate(log_weights=log_weights, applied=False, num_invalid=num_invalid)
    return LikelihoodUpdate(log_weights=posterior - total, applied=True, num_invalid=num_invalid)


class ParticleFilter:
    """BEV-Patch-PF's particle filter over SE(2) poses (docs/design.md §2; its defaults: §3.1).

    Args:
        config: the filter's parameters.
        device: where the particles live.
        observation_model: scores poses against observations; required for steps that pass an
            observation.
        dtype: floating dtype of the particle poses (map-local metres: float32 keeps ~1 mm at 10 km).

    Usage::

        pf = ParticleFilter(FilterConfig(), "cuda", observation_model=model)
        g = torch.Generator().manual_seed(0)
        state = pf.init(pose_map, g, timestamp_s=frame.timestamp_s)
        for u, obs, t in stream:
            state, info = pf.step(state, u, obs, g, timestamp_s=t)
    """

    def __init__(
        self,
        config: FilterConfig,
        device: torch.device | str = "cpu",
        *,
        observation_model: ObservationModel[Any] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.config = config
        self.device = torch.device(device)
        self.observation_model = observation_model
        self.dtype = dtype
        self._jitter = torch.tensor(config.resample_jitter, dtype=dtype, device=self.device)

    # -- initialisation ---------------------------------------------------------------------------

    def init(
        self,
        pose: Tensor | Sequence[float],
        generator: torch.Generator,
        timestamp_s: float = 0.0,
        *,
        sigma: Tensor | Sequence[float] | None = None,
    ) -> FilterState:
        """A fresh state: N particles drawn around a pose.

        Args:
            pose: (3,) initial pose `(x, y, θ)` in the map-local frame.
            generator: source of the initial spread.
            timestamp_s: timestamp of the state.
            sigma: (3,) std (m, m, rad); default `(init_sigma_xy_m, init_sigma_xy_m, init_sigma_yaw_rad)`.

        Returns:
            The initial `FilterState` (step 0).
        """
        cfg = self.config
        if sigma is None:
            sigma = (cfg.init_sigma_xy_m, cfg.init_sigma_xy_m, cfg.init_sigma_yaw_rad)
        particles = ParticleSet.gaussian(
            pose, sigma, cfg.num_particles, generator, timestamp_s, device=self.device, dtype=self.dtype
        )
        return self.state_from_particles(particles)

    def state_from_particles(self, particles: ParticleSet) -> FilterState:
        """A fresh state (step 0, σ̄² at its initial value, no motion history) around given particles."""
        particles = particles.to(self.device)
        return FilterState(
            particles=particles,
            sigma2_ema=float(self.config.sigma_ema_init),
            recent_motions=torch.zeros(0, 3, dtype=particles.poses.dtype, device=self.device),
            step_count=0,
        )

    # -- the step ---------------------------------------------------------------------------------

    def step(
        self,
        state: FilterState,
        odometry: Tensor | Sequence[float] | None,
        observation: Any | None,
        generator: torch.Generator,
        *,
        timestamp_s: float | None = None,
    ) -> tuple[FilterState, StepInfo]:
        """One filter step: predict with `odometry`, update with `observation`, maybe resample.

        Args:
            state: the state at t-1 (not modified).
            odometry: (3,) SE(2) increment `u_t = T_odom_{t-1}⁻¹ ⊕ T_odom_t`, or None for no motion
                information (no prediction, no added noise).
            observation: the frame's observation for `observation_model`, or None (predict only).
            generator: all randomness of the step (motion noise, resampling offset, jitter).
            timestamp_s: timestamp of the new state; default: keep the previous one.

        Returns:
            The new state and a `StepInfo`.

        Raises:
            ValueError: the odometry is not a finite (3,) vector, the state is on another device, an
                observation is given without an observation model, or the model returns scores of
                the wrong shape.
        """
        cfg = self.config
        particles = state.particles
        if particles.device != self.device:
            raise ValueError(f"the state is on {particles.device} but the filter on {self.device}; use state.to()")
        poses, log_weights = particles.poses, particles.log_weights
        n = particles.num_particles
        recent_motions = state.recent_motions
        reasons: list[str] = []

        # 1. predict
        motion_sigma = None
        if odometry is not None:
            u = torch.as_tensor(odometry, dtype=poses.dtype).to(self.device)
            if u.shape != (3,):
                raise ValueError(f"odometry increment must have shape (3,) = (dx, dy, dtheta), got {tuple(u.shape)}")
            if not bool(torch.isfinite(u).all()):
                raise ValueError(f"odometry increment must be finite, got {u.tolist()}")
            recent_motions = push_motion(recent_motions, u, cfg.motion_cv_window)
            motion_sigma = motion_noise_sigma(u, recent_motions, cfg)
            poses = sample_motion(poses, u, motion_sigma, generator)

        # 2. update
        sigma2_ema = state.sigma2_ema
        alpha = sigma2 = None
        updated = False
        num_invalid = 0
        score_max = score_mean = math.nan
        if observation is not None:
            if self.observation_model is None:
                raise ValueError("an observation was given but the ParticleFilter has no observation_model")
            sigma2 = self.observation_model.uncertainty(observation)
            sigma2 = None if sigma2 is None else float(sigma2)
            if sigma2 is not None and not (math.isfinite(sigma2) and sigma2 >= 0):
                reasons.append(
                    f"frame uncertainty sigma2={sigma2} is not a finite non-negative number; observation ignored"
                )
            else:
                scores = self.observation_model.log_likelihood(poses, observation)
                if scores.shape != (n,):
                    raise ValueError(
                        f"{type(self.observation_model).__name__}.log_likelihood returned shape "
                        f"{tuple(scores.shape)}, expected ({n},)"
                    )
                new_ema = sigma2_ema if sigma2 is None else ema_update(sigma2_ema, sigma2, cfg.sigma_ema_rate)
                alpha = 1.0
                if cfg.use_uncertainty and sigma2 is not None:
                    alpha = attenuation(new_ema, cfg.tau_alpha, cfg.gamma)
                result = apply_log_likelihood(log_weights, scores.to(log_weights), alpha / cfg.tau_s)
                num_invalid = result.num_invalid
                finite = scores[torch.isfinite(scores)]
                if finite.numel():
                    score_max, score_mean = float(finite.max()), float(finite.float().mean())
                if num_invalid:
                    reasons.append(f"{num_invalid} of {n} log-likelihoods were NaN or +inf; treated as -inf")
                if result.applied:
                    log_weights, sigma2_ema, updated = result.log_weights, new_ema, True
                else:
                    alpha = None
                    reasons.append("no particle with weight has a finite log-likelihood; observation ignored")

        # 3. estimate, then resample
        posterior = replace(particles, poses=poses, log_weights=log_weights)
        estimate = posterior.estimate()
        covariance = posterior.covariance(estimate)
        ess = float(effective_sample_size(log_weights))
        ess_threshold = cfg.ess_threshold_frac * n
        resampled = ess < ess_threshold
        if resampled:
            indices = systematic_resample(log_weights, generator)
            poses = poses[indices]
            if bool((self._jitter > 0).any()):
                poses = apply_jitter(poses, self._jitter, generator)
            log_weights = torch.full_like(log_weights, -math.log(n))

        new_timestamp = particles.timestamp_s if timestamp_s is None else float(timestamp_s)
        new_state = FilterState(
            particles=ParticleSet(poses=poses, log_weights=log_weights, timestamp_s=new_timestamp),
            sigma2_ema=sigma2_ema,
            recent_motions=recent_motions,
            step_count=state.step_count + 1,
        )
        info = StepInfo(
            step=new_state.step_count,
            timestamp_s=new_timestamp,
            predicted=odometry is not None,
            updated=updated,
            ess=ess,
            ess_threshold=ess_threshold,
            resampled=resampled,
            alpha=alpha,
            sigma2=sigma2,
            sigma2_ema=sigma2_ema,
            motion_sigma=None if motion_sigma is None else motion_sigma.detach().cpu(),
            estimate=estimate.detach().to("cpu", torch.float64),
            covariance=covariance.detach().to("cpu", torch.float64),
            num_invalid=num_invalid,
            score_max=score_max,
            score_mean=score_mean,
            degenerate=bool(reasons),
            reason="; ".join(reasons),
        )
        return new_state, info
