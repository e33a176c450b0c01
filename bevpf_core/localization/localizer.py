"""The localizers' types: what a localizer reports per frame and the particle-filter localizer.

`Localizer` is what `RunStepper` (`bevpf_core.localization.runner`) steps: the particle filter on a
frame observation model (`ParticleFilterLocalizer`: BEV-Patch-PF with the learned model, or the
retrieval PF), the baselines (`bevpf_core.localization.baselines`) and the recovering wrapper
(`bevpf_core.localization.recovery`) all implement it. They live here, apart from the runner, so that
the runner can build any of them and each can import these types without an import cycle.

Convention: everything a localizer holds is in the map-local frame (UTM − `GeoMap.origin_utm`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from bevpf_core.config.schema import FilterConfig
from bevpf_core.data.frame import Frame
from bevpf_core.filter.particle_filter import FilterState, ParticleFilter, StepInfo
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.filter.resampling import systematic_resample
from bevpf_core.geometry import se2
from bevpf_core.localization.observation import ScoreRecord

__all__ = [
    "TIMING_KEYS",
    "Estimate",
    "FrameObservationModel",
    "Localizer",
    "ParticleFilterLocalizer",
    "ParticleFilterState",
    "odometry_increment",
]

TIMING_KEYS = ("load", "ground", "aerial", "score", "filter", "total")
"""Stages a frame's timings are given in (`Estimate.timings_s`, `FrameResult.timings_s`)."""


@dataclass(frozen=True, eq=False)
class Estimate:
    """What a localizer reports for one frame (map-local frame).

    Attributes:
        pose_local: (3,) float64 estimate (x, y, θ).
        covariance: (3, 3) float64 covariance (m², m·rad, rad²), NaN entries where unknown.
        ess: effective sample size after the update (NaN without particles).
        alpha: the likelihood attenuation α used, or None (no observation applied).
        sigma2: the frame uncertainty σ² the observation model reported, or None.
        crop_center_local_xy: (2,) float64 centre of the aerial crop scored on, or None.
        aerial_computed: a new aerial crop was encoded this frame (None without an aerial model).
        timings_s: seconds spent per stage (`TIMING_KEYS` except "load" and "total").
        step_info: the filter's `StepInfo`, or None for non-filter methods.
        particles: the particle set after the step (map-local), or None.
        observation: the frame's observation (`BevObservation` for BEV-Patch-PF, `RetrievalObservation`
            for the retrieval PF), or None.
    """

    pose_local: np.ndarray
    covariance: np.ndarray
    ess: float = math.nan
    alpha: float | None = None
    sigma2: float | None = None
    crop_center_local_xy: np.ndarray | None = None
    aerial_computed: bool | None = None
    timings_s: Mapping[str, float] = field(default_factory=dict)
    step_info: StepInfo | None = None
    particles: ParticleSet | None = None
    observation: Any = None


class Localizer(Protocol):
    """A localization method, stepped frame by frame (map-local frame)."""

    def start(self, frame: Frame, pose_local: np.ndarray) -> Estimate | None:
        """Initialise at a known pose (3,) at the first frame and process that frame.

        Returns the estimate at the first frame, or None when the method has none for it.
        """
        ...

    def step(self, frame: Frame, increment: np.ndarray) -> Estimate | None:
        """Process the next frame, given the odometry increment (3,) since the previous one.

        Returns the estimate, or None when the method has none for this frame (e.g. no GPS fix).
        """
        ...

    def save_state(self) -> Any:
        """An immutable snapshot of everything the method carries between frames."""
        ...

    def restore_state(self, state: Any) -> None:
        """Return to a `save_state` snapshot: the next `step` behaves exactly as it did after it."""
        ...


class FrameObservationModel(Protocol):
    """An observation model that turns a `Frame` into its observation (the learned and retrieval models)."""

    last: ScoreRecord | None

    def observe(self, frame: Frame, prior_log_weights: Tensor | None = None) -> Any: ...

    def uncertainty(self, observation: Any) -> float | None: ...

    def log_likelihood(self, poses: Tensor, observation: Any) -> Tensor: ...


@dataclass(frozen=True, eq=False)
class ParticleFilterState:
    """A `ParticleFilterLocalizer` between two frames (references, no copies: everything is immutable).

    Attributes:
        filter_state: the filter's state (None before `start`).
        generator_state: the filter generator's state (`torch.Generator.get_state()`).
        aerial: the observation model's current aerial crop (`AerialFeatureCache.current`), or None.
    """

    filter_state: FilterState | None
    generator_state: Tensor
    aerial: Any


class ParticleFilterLocalizer:
    """`ParticleFilter` + a frame observation model: BEV-Patch-PF (learned model) or the retrieval PF.

    The first frame initialises the particles around the start pose (or takes given particles) and
    updates them with that frame's observation (no prediction); every later frame predicts with its
    odometry increment, then updates.

    Args:
        pf: the filter (its `observation_model` must be `model`).
        model: the frame observation model.
        generator: all the filter's randomness (on the CPU, so runs reproduce across devices).
    """

    def __init__(self, pf: ParticleFilter, model: FrameObservationModel, generator: torch.Generator) -> None:
        if pf.observation_model is not model:
            raise ValueError("ParticleFilterLocalizer: pf.observation_model must be the given model")
        self.pf = pf
        self.model = model
        self.generator = generator
        self.state: FilterState | None = None

    def start(
        self,
        frame: Frame,
        pose_local: np.ndarray,
        *,
        sigma_xy_m: float | None = None,
        sigma_yaw_rad: float | None = None,
    ) -> Estimate:
        """Draw the particles around a pose (3,) and update them with the frame.

        Args:
            frame: the first frame.
            pose_local: (3,) map-local pose.
            sigma_xy_m, sigma_yaw_rad: the spread; default the config's `init_sigma_xy_m` / `init_sigma_yaw_rad`.
        """
        cfg = self.pf.config
        sigma = (
            cfg.init_sigma_xy_m if sigma_xy_m is None else float(sigma_xy_m),
            cfg.init_sigma_xy_m if sigma_xy_m is None else float(sigma_xy_m),
            cfg.init_sigma_yaw_rad if sigma_yaw_rad is None else float(sigma_yaw_rad),
        )
        if not all(math.isfinite(v) and v >= 0 for v in sigma):
            raise ValueError(f"the initial spread must be finite and non-negative, got {sigma}")
        self._invalidate_aerial()
        self.state = self.pf.init(
            torch.as_tensor(np.asarray(pose_local, dtype=np.float64)),
            self.generator,
            timestamp_s=frame.timestamp_s,
            sigma=sigma,
        )
        return self._update(frame, None)

    def start_from_particles(self, frame: Frame, particles: ParticleSet) -> Estimate:
        """Take a given particle set (e.g. from global initialisation) and update it with the frame."""
        self._invalidate_aerial()
        self.state = self.pf.state_from_particles(particles)
        return self._update(frame, None)

    def step(self, frame: Frame, increment: np.ndarray) -> Estimate:
        if self.state is None:
            raise RuntimeError("ParticleFilterLocalizer.step before start")
        return self._update(frame, increment)

    def save_state(self) -> ParticleFilterState:
        cache = getattr(self.model, "cache", None)
        return ParticleFilterState(
            filter_state=self.state,
            generator_state=self.generator.get_state(),
            aerial=None if cache is None else cache.current,
        )

    def restore_state(self, state: ParticleFilterState) -> None:
        self.state = state.filter_state
        self.generator.set_state(state.generator_state)
        cache = getattr(self.model, "cache", None)
        if cache is not None:
            cache.restore(state.aerial)

    def shift_particles(self, offset_xy: np.ndarray) -> None:
        """Move every particle by the same (dx, dy) map-local metres; headings and weights unchanged.

        A kidnap: the filter is put where the robot is not (`bevpf_core.localization.robustness`).

        Raises:
            RuntimeError: before `start`. ValueError: the offset is not a finite (2,).
        """
        if self.state is None:
            raise RuntimeError("ParticleFilterLocalizer.shift_particles before start")
        offset = np.asarray(offset_xy, dtype=np.float64)
        if offset.shape != (2,) or not np.isfinite(offset).all():
            raise ValueError(f"the particles' offset must be a finite (dx, dy), got {offset.tolist()}")
        particles = self.state.particles
        shift = torch.tensor([offset[0], offset[1], 0.0], dtype=particles.poses.dtype, device=particles.device)
        self.state = replace(self.state, particles=replace(particles, poses=particles.poses + shift))

    def set_filter_config(self, config: FilterConfig) -> None:
        """Use new filter parameters from the next step on.

        A new `num_particles` resamples the current set to that count (systematic, equal weights), so
        the cloud's distribution is kept.
        """
        self.pf = ParticleFilter(config, self.pf.device, observation_model=self.model, dtype=self.pf.dtype)
        state = self.state
        if state is not None and state.particles.num_particles != config.num_particles:
            particles = state.particles
            idx = systematic_resample(particles.log_weights, self.generator, config.num_particles)
            n = config.num_particles
            log_w = torch.full((n,), -math.log(n), dtype=particles.log_weights.dtype, device=particles.device)
            self.state = replace(state, particles=replace(particles, poses=particles.poses[idx], log_weights=log_w))

    def _invalidate_aerial(self) -> None:
        cache = getattr(self.model, "cache", None)
        if cache is not None:
            cache.invalidate()

    def _update(self, frame: Frame, increment: np.ndarray | None) -> Estimate:
        assert self.state is not None
        start = time.perf_counter()
        observation = self.model.observe(frame, prior_log_weights=self.state.particles.log_weights)
        ground_s = time.perf_counter() - start
        self.model.last = None
        start = time.perf_counter()
        u = None if increment is None else torch.as_tensor(np.asarray(increment, dtype=np.float64))
        self.state, info = self.pf.step(self.state, u, observation, self.generator, timestamp_s=frame.timestamp_s)
        step_s = time.perf_counter() - start
        record = self.model.last
        aerial_s = record.aerial_s if record else 0.0
        score_s = record.score_s if record else 0.0
        return Estimate(
            pose_local=info.estimate.numpy().astype(np.float64),
            covariance=info.covariance.numpy().astype(np.float64),
            ess=info.ess,
            alpha=info.alpha,
            sigma2=info.sigma2,
            crop_center_local_xy=None if record is None else record.crop_center_local_xy,
            aerial_computed=None if record is None else record.aerial_computed,
            timings_s={"ground": ground_s, "aerial": aerial_s, "score": score_s,
                       "filter": max(step_s - aerial_s - score_s, 0.0)},
            step_info=info,
            particles=self.state.particles,
            observation=observation,
        )


def odometry_increment(odom_prev: np.ndarray, odom_curr: np.ndarray) -> np.ndarray:
    """`u_t = T_odom_{t-1}⁻¹ ⊕ T_odom_t` of two (3,) odometry poses, float64 (3,)."""
    a = torch.as_tensor(np.asarray(odom_prev, dtype=np.float64))
    b = torch.as_tensor(np.asarray(odom_curr, dtype=np.float64))
    return se2.relative(a, b).numpy()
