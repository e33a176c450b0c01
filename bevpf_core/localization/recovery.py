"""Lost-track detection and recovery for the particle filter.

A tracking filter's best particle scores about as high frame after frame (the BEV matches the aerial
patch under the true pose); when the cloud has lost the robot — a kidnap, a wrong global mode, a long
stretch of misleading observations — no particle sits on the truth and the best raw score falls to the
level of unrelated poses (lite on the demo world: 0.35–0.45 tracking, 0.05–0.2 lost). `LostTrackMonitor`
keeps running statistics of that best score over healthy frames and calls a frame *suspicious* when

* the best raw score falls below its running mean by more than ``max(score_drop_z · std, min_score_drop)``,
* or the effective sample size collapses below ``min_ess_frac · N``,
* or the cloud's position spread exceeds ``max_spread_m``;

`patience_frames` suspicious frames in a row declare the track lost; suspicious frames in the
`cooldown_frames` after that do not count (the recovery settles), so the next alarm comes at the
earliest `cooldown_frames + patience_frames` frames later.

`RecoveringLocalizer` is a `ParticleFilterLocalizer` that, on "lost", replaces a share `reinject_frac`
of the particles by particles seeded at the modes of a global search (`global_init.global_localize`
over the whole map, or within `search_radius_m` of the estimate, with the last `search_frames` frames
and their odometry), or — action "spread" — drawn around the estimate with a large σ, or — action
"none" — by nothing (detection only); each time it records a `RecoveryEvent`.

The raw scores come from `ScoreTap`, a pass-through observation model that keeps the last frame's
scores (the filter itself returns weights only).

Usage::

    features = encode_map_features(net, geomap)
    # Whole-map features: re-injected particles far from the cloud are scored where they are.
    tap = ScoreTap(LearnedObservationModel(net, geomap, cache=MapFeatureCache(features, geomap)))
    pf = ParticleFilter(config.filter, observation_model=tap)
    localizer = RecoveringLocalizer(pf, tap, generator, RecoveryConfig(), net=net, map_features=features)
    # then as any `Localizer`: start(frame, pose_local), step(frame, increment); events in .events

Convention: map-local poses (UTM − `GeoMap.origin_utm`); scores are the observation model's raw s ∈ [−1, 1].
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bevpf_core.config.localization import RecoveryConfig
from bevpf_core.data.frame import Frame
from bevpf_core.filter.particle_filter import ParticleFilter, StepInfo
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geometry import se2
from bevpf_core.localization.global_init import (
    GlobalInitConfig,
    MapFeatures,
    global_localize,
    particles_from_modes,
    relative_poses,
)
from bevpf_core.localization.localizer import (
    Estimate,
    FrameObservationModel,
    ParticleFilterLocalizer,
)
from bevpf_core.networks.model import BevPatchNet

__all__ = [
    "FrameHealth",
    "LostDecision",
    "LostTrackMonitor",
    "MonitorState",
    "RecoveringLocalizer",
    "RecoveryConfig",
    "RecoveryEvent",
    "RecoveryState",
    "ScoreTap",
    "frame_health",
    "mix_particles",
    "update_monitor",
]


# ---------------------------------------------------------------------------------------- the tap


class ScoreTap:
    """A pass-through `FrameObservationModel` that keeps the last raw scores.

    `ParticleFilter.step` returns weights, not the raw scores the monitor needs; put the tap between
    the filter and the model (`ParticleFilter(..., observation_model=tap)`, `ParticleFilterLocalizer(pf,
    tap, generator)`). Everything else is the wrapped model's.

    Args:
        model: the frame observation model (e.g. `LearnedObservationModel`).

    Attributes:
        last_scores: (N,) raw scores of the last `log_likelihood` call, or None.
    """

    def __init__(self, model: FrameObservationModel) -> None:
        self.model = model
        self.last_scores: Tensor | None = None

    @property
    def cache(self) -> Any:
        """The wrapped model's aerial feature cache (None without one), for the localizer's crop handling."""
        return getattr(self.model, "cache", None)

    @property
    def last(self) -> Any:
        """The wrapped model's `ScoreRecord` of its last `log_likelihood` (read and reset by the localizer)."""
        return self.model.last

    @last.setter
    def last(self, value: Any) -> None:
        self.model.last = value

    def observe(self, frame: Frame, prior_log_weights: Tensor | None = None) -> Any:
        self.last_scores = None
        return self.model.observe(frame, prior_log_weights=prior_log_weights)

    def uncertainty(self, observation: Any) -> float | None:
        return self.model.uncertainty(observation)

    def log_likelihood(self, poses: Tensor, observation: Any) -> Tensor:
        scores = self.model.log_likelihood(poses, observation)
        self.last_scores = scores.detach()
        return scores


# ---------------------------------------------------------------------------------------- the monitor


@dataclass(frozen=True)
class FrameHealth:
    """The statistics of one filter step the monitor judges.

    Attributes:
        score_max: the best raw score of the predicted particles.
        score_mean: their mean raw score.
        ess_frac: ESS after the update / N, in (0, 1].
        spread_m: √(σ_x² + σ_y²) of the posterior, metres.
        updated: the observation changed the weights (False: nothing to judge).
    """

    score_max: float
    score_mean: float
    ess_frac: float
    spread_m: float
    updated: bool


def frame_health(scores: Tensor | None, info: StepInfo) -> FrameHealth:
    """A step's `FrameHealth` from the raw scores (`ScoreTap.last_scores`) and its `StepInfo`.

    Args:
        scores: (N,) raw scores of the step, or None when the step scored nothing.
        info: the filter's step info (ESS, covariance, whether it updated).
    """
    cov = info.covariance
    spread = math.sqrt(max(float(cov[0, 0]) + float(cov[1, 1]), 0.0))
    if scores is None or scores.numel() == 0:
        return FrameHealth(math.nan, math.nan, math.nan, spread, False)
    finite = scores[torch.isfinite(scores)].float()
    if finite.numel() == 0:
        return FrameHealth(math.nan, math.nan, info.ess / scores.numel(), spread, False)
    return FrameHealth(
        score_max=float(finite.max()),
        score_mean=float(finite.mean()),
        ess_frac=info.ess / scores.numel(),
        spread_m=spread,
        updated=info.updated,
    )


@dataclass(frozen=True)
class MonitorState:
    """Everything `LostTrackMonitor` carries between frames (immutable: keep one per frame to step back).

    Attributes:
        frames: frames judged (updated steps) since the start.
        baseline_mean, baseline_var: running mean and variance of the best score over healthy frames.
        suspicious_run: consecutive suspicious frames so far.
        cooldown_left: frames left of the cool-down after a "lost" (suspicious frames in it do not count).
    """

    frames: int = 0
    baseline_mean: float = math.nan
    baseline_var: float = 0.0
    suspicious_run: int = 0
    cooldown_left: int = 0


@dataclass(frozen=True)
class LostDecision:
    """The monitor's verdict on one frame.

    Attributes:
        lost: the track is declared lost at this frame (recover now).
        suspicious: the frame looked wrong (see `reason`).
        reason: what was wrong, human-readable ("" when healthy).
        score_drop_z: (running mean − best score) / running std (NaN before the statistics exist).
    """

    lost: bool
    suspicious: bool
    reason: str
    score_drop_z: float


def update_monitor(config: RecoveryConfig, state: MonitorState, health: FrameHealth) -> tuple[MonitorState, LostDecision]:
    """One frame of lost-track detection: a pure function of the config, the state and the frame's health.

    Returns:
        The new state and the decision. Frames without an update (`health.updated` False) change
        nothing; warm-up frames only feed the statistics.
    """
    if not health.updated or not math.isfinite(health.score_max):
        return state, LostDecision(False, False, "", math.nan)
    x = health.score_max
    if state.frames < config.warmup_frames or not math.isfinite(state.baseline_mean):
        mean, var = _ema(state.baseline_mean, state.baseline_var, x, 1.0 / (state.frames + 1))
        return replace(state, frames=state.frames + 1, baseline_mean=mean, baseline_var=var), LostDecision(
            False, False, "", math.nan
        )
    std = max(math.sqrt(state.baseline_var), config.min_score_std)
    z = (state.baseline_mean - x) / std
    reasons = []
    margin = max(config.score_drop_z * std, config.min_score_drop)
    if state.baseline_mean - x > margin:
        reasons.append(f"best score {x:.3f} < running mean {state.baseline_mean:.3f} − {margin:.3f} (z {z:.1f})")
    if config.min_ess_frac > 0 and health.ess_frac < config.min_ess_frac:
        reasons.append(f"ESS {health.ess_frac:.3f}·N < {config.min_ess_frac}·N")
    if health.spread_m > config.max_spread_m:
        reasons.append(f"cloud spread {health.spread_m:.1f} m > {config.max_spread_m} m")
    suspicious = bool(reasons)
    frames = state.frames + 1
    lost = False
    if not suspicious:
        mean, var = _ema(state.baseline_mean, state.baseline_var, x, config.baseline_rate)
        state = replace(state, frames=frames, baseline_mean=mean, baseline_var=var, suspicious_run=0)
    elif state.cooldown_left > 0:
        # A recovery is settling: the frame is reported, not counted towards the next alarm.
        state = replace(state, frames=frames, suspicious_run=0)
    else:
        state = replace(state, frames=frames, suspicious_run=state.suspicious_run + 1)
        if state.suspicious_run >= config.patience_frames:
            lost = True
            state = replace(state, suspicious_run=0, cooldown_left=config.cooldown_frames + 1)
    if state.cooldown_left > 0:
        state = replace(state, cooldown_left=state.cooldown_left - 1)
    reason = "; ".join(reasons)
    if lost:
        reason = f"{reason} ({config.patience_frames} frames in a row)"
    return state, LostDecision(lost, suspicious, reason, z)


def _ema(mean: float, var: float, x: float, rate: float) -> tuple[float, float]:
    """Exponentially weighted mean and variance (West's update); a NaN mean starts at x."""
    if not math.isfinite(mean):
        return x, 0.0
    delta = x - mean
    return mean + rate * delta, (1.0 - rate) * (var + rate * delta * delta)


class LostTrackMonitor:
    """`update_monitor` with its state held: one `update` per filter step.

    Args:
        config: thresholds.
        state: where to start (default: a fresh `MonitorState`).
    """

    def __init__(self, config: RecoveryConfig, state: MonitorState | None = None) -> None:
        self.config = config
        self.state = MonitorState() if state is None else state

    def update(self, health: FrameHealth) -> LostDecision:
        """Judge one frame; the state advances."""
        self.state, decision = update_monitor(self.config, self.state, health)
        return decision

    def reset(self) -> None:
        """Forget the statistics (e.g. after a re-initialisation)."""
        self.state = MonitorState()


# ---------------------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryEvent:
    """One recovery.

    Attributes:
        frame_index: `Frame.index` of the frame the track was declared lost at.
        timestamp_s: its stamp.
        reason: the monitor's reason.
        action: "global" (search over the whole map), "window" (search within `search_radius_m`), "spread"
            or "none" (detection only: nothing was changed).
        num_injected: particles replaced.
        estimate_local: (3,) float64 the estimate when declared lost (map-local).
        best_mode_local: (3,) float64 the best mode of the search, or None for "spread".
        best_mode_score: its score, or None.
        search_s: wall time of the search (0 for "spread"), seconds.
    """

    frame_index: int
    timestamp_s: float
    reason: str
    action: str
    num_injected: int
    estimate_local: np.ndarray
    best_mode_local: np.ndarray | None
    best_mode_score: float | None
    search_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values."""
        return {
            "frame_index": self.frame_index,
            "timestamp_s": self.timestamp_s,
            "reason": self.reason,
            "action": self.action,
            "num_injected": self.num_injected,
            "estimate_local": self.estimate_local.tolist(),
            "best_mode_local": None if self.best_mode_local is None else self.best_mode_local.tolist(),
            "best_mode_score": self.best_mode_score,
            "search_s": self.search_s,
        }


def mix_particles(particles: ParticleSet, injected: ParticleSet, generator: torch.Generator) -> ParticleSet:
    """Replace part of a particle set by new particles, keeping N.

    The N − M kept particles are drawn from `particles` by their weights (multinomial, with replacement);
    the result is equally weighted.

    Args:
        particles: the current set (N).
        injected: the M ≤ N new particles.
        generator: source of the draw (its device is used for it).

    Returns:
        N particles: the kept ones, then the injected ones, uniform log-weights.
    """
    n, m = particles.num_particles, injected.num_particles
    if m > n:
        raise ValueError(f"cannot inject {m} particles into a set of {n}")
    keep = n - m
    poses = injected.poses.to(particles.poses)
    if keep > 0:
        weights = particles.weights.to(generator.device, torch.float64)
        index = torch.multinomial(weights, keep, replacement=True, generator=generator).to(particles.device)
        poses = torch.cat([particles.poses[index], poses])
    log_weights = torch.full((n,), -math.log(n), dtype=particles.log_weights.dtype, device=particles.device)
    return ParticleSet(poses=poses, log_weights=log_weights, timestamp_s=particles.timestamp_s)


@dataclass(frozen=True, eq=False)
class RecoveryState:
    """A `RecoveringLocalizer` between two frames (immutable references), for stepping back.

    Attributes:
        localizer: `ParticleFilterLocalizer.save_state()` (filter state, generator, aerial crop).
        monitor: the monitor's state.
        recent: the last `search_frames` (observation, odometry pose) pairs, oldest first; the odometry
            pose is the increments composed since the start (any fixed origin serves relative poses).
        odom_pose: (3,) float64 the composed odometry pose of the last frame.
        num_events: events recorded so far (`RecoveringLocalizer.events` is truncated to it on restore).
    """

    localizer: Any
    monitor: MonitorState
    recent: tuple[tuple[Any, np.ndarray], ...]
    odom_pose: np.ndarray
    num_events: int


class RecoveringLocalizer(ParticleFilterLocalizer):
    """A `ParticleFilterLocalizer` with lost-track detection and particle re-injection.

    After every step the frame's `FrameHealth` goes to the monitor; when it declares the track lost,
    a share of the particles is replaced (`RecoveryConfig.action`) — the filter's next step predicts and
    weighs them with the next frame. The estimate returned for the frame is the filter's, before the
    re-injection. Everything else is `ParticleFilterLocalizer`'s (it is one, so `RunStepper` drives it).

    Args:
        pf: the filter; its observation model must be `tap`.
        tap: the `ScoreTap` around the frame observation model.
        generator: all the filter's randomness, the re-injection's included.
        config: detection thresholds and the recovery action.
        net: the network (action "global": its BEVs are searched on `map_features`).
        map_features: `encode_map_features` of the map (action "global"). Score the particles on them
            too (`MapFeatureCache` as the model's cache), or particles re-injected far from the cloud
            fall outside its crop.
        search: the global search's settings (`yaw_bins`, `top_k`, particle σ at the modes, …);
            default `GlobalInitConfig()`.

    Attributes:
        events: the `RecoveryEvent`s so far.
        last_health, last_decision: of the last step (None before the first).
    """

    def __init__(
        self,
        pf: ParticleFilter,
        tap: ScoreTap,
        generator: torch.Generator,
        config: RecoveryConfig,
        *,
        net: BevPatchNet | None = None,
        map_features: MapFeatures | None = None,
        search: GlobalInitConfig | None = None,
    ) -> None:
        if not isinstance(tap, ScoreTap):
            raise ValueError(
                f"RecoveringLocalizer needs a ScoreTap around its observation model, got {type(tap).__name__}"
            )
        if config.action == "global" and (net is None or map_features is None):
            raise ValueError("RecoveringLocalizer: action 'global' needs net and map_features (encode_map_features)")
        super().__init__(pf, tap, generator)
        self.recovery = config
        self.net = net
        self.map_features = map_features
        self.search = GlobalInitConfig() if search is None else search
        self.monitor = LostTrackMonitor(config)
        self.events: list[RecoveryEvent] = []
        self.last_health: FrameHealth | None = None
        self.last_decision: LostDecision | None = None
        self._recent: tuple[tuple[Any, np.ndarray], ...] = ()
        self._odom = np.zeros(3)

    @property
    def tap(self) -> ScoreTap:
        """The observation model (the tap around the frame model)."""
        return self.model  # type: ignore[return-value]

    # -- the Localizer protocol ---------------------------------------------------------------------

    def start(
        self,
        frame: Frame,
        pose_local: np.ndarray,
        *,
        sigma_xy_m: float | None = None,
        sigma_yaw_rad: float | None = None,
    ) -> Estimate:
        """Initialise the filter around a pose (fresh monitor) and process the frame."""
        self._reset()
        estimate = super().start(frame, pose_local, sigma_xy_m=sigma_xy_m, sigma_yaw_rad=sigma_yaw_rad)
        return self._after(frame, estimate, None)

    def start_from_particles(self, frame: Frame, particles: ParticleSet) -> Estimate:
        """Initialise the filter with given particles (e.g. `particles_from_modes`) and process the frame."""
        self._reset()
        return self._after(frame, super().start_from_particles(frame, particles), None)

    def step(self, frame: Frame, increment: np.ndarray) -> Estimate:
        """Predict with the odometry increment, update with the frame, then judge the track."""
        return self._after(frame, super().step(frame, increment), increment)

    # -- state --------------------------------------------------------------------------------------

    def save_state(self) -> RecoveryState:
        """Everything carried between frames: the filter localizer's state and the monitor's."""
        return RecoveryState(
            super().save_state(), self.monitor.state, self._recent, self._odom.copy(), len(self.events)
        )

    def restore_state(self, state: RecoveryState) -> None:
        """Go back to a saved state: the next `step` behaves as it did after it (later events are dropped)."""
        super().restore_state(state.localizer)
        self.monitor.state = state.monitor
        self._recent = state.recent
        self._odom = state.odom_pose.copy()
        del self.events[state.num_events :]

    def _reset(self) -> None:
        self.monitor.reset()
        self._recent = ()
        self._odom = np.zeros(3)
        self.last_health = self.last_decision = None

    # -- the work -----------------------------------------------------------------------------------

    def _after(self, frame: Frame, estimate: Estimate, increment: np.ndarray | None) -> Estimate:
        if increment is not None:
            self._odom = se2.compose(torch.as_tensor(self._odom), torch.as_tensor(np.asarray(increment, float))).numpy()
        self._recent = (*self._recent, (estimate.observation, self._odom.copy()))[-self.recovery.search_frames :]
        assert estimate.step_info is not None
        self.last_health = frame_health(self.tap.last_scores, estimate.step_info)
        self.last_decision = self.monitor.update(self.last_health)
        if self.last_decision.lost:
            self._recover(frame, estimate, self.last_decision.reason)
        return estimate

    def _recover(self, frame: Frame, estimate: Estimate, reason: str) -> None:
        state = self.state
        assert state is not None
        particles = state.particles
        n = particles.num_particles
        m = max(1, int(round(self.recovery.reinject_frac * n)))
        pose = np.asarray(estimate.pose_local, dtype=np.float64)
        start = time.perf_counter()
        best_pose = best_score = None
        injected = None
        if self.recovery.action == "none":
            action, m = "none", 0
        elif self.recovery.action == "spread":
            action = "spread"
            sigma_xy, sigma_yaw = self.recovery.spread_sigma_xy_m, self.recovery.spread_sigma_yaw_rad
            sigma = (sigma_xy, sigma_xy, sigma_yaw)
            injected = ParticleSet.gaussian(
                torch.as_tensor(pose), sigma, m, self.generator, particles.timestamp_s,
                device=particles.device, dtype=particles.poses.dtype,
            )
        else:
            assert self.net is not None and self.map_features is not None
            radius = self.recovery.search_radius_m
            action = "global" if radius is None else "window"
            bevs = [obs.bev for obs, _ in self._recent]
            T_ref_robot = relative_poses(np.stack([odom for _, odom in self._recent]))
            result = global_localize(
                self.net, self.map_features, bevs, T_ref_robot, self.search,
                near_local_xy=None if radius is None else pose[:2], radius_m=radius,
            )
            best_pose, best_score = result.modes[0].pose_local, result.modes[0].score
            injected = particles_from_modes(
                result.modes, m, self.search.sigma_xy_m, self.search.sigma_yaw_rad, self.generator,
                temperature=self.search.mode_temperature, timestamp_s=particles.timestamp_s,
                device=particles.device, dtype=particles.poses.dtype,
            )
        if injected is not None:
            self.state = replace(state, particles=mix_particles(particles, injected, self.generator))
        self.events.append(
            RecoveryEvent(
                frame_index=int(frame.index),
                timestamp_s=float(frame.timestamp_s),
                reason=reason,
                action=action,
                num_injected=m,
                estimate_local=pose,
                best_mode_local=None if best_pose is None else np.asarray(best_pose, dtype=np.float64),
                best_mode_score=best_score,
                search_s=time.perf_counter() - start,
            )
        )
