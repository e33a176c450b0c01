"""The localisation health an operator reads at a glance: *tracking*, *uncertain* or *lost*, with the reason.

Derived from what the filter already knows after each step (`StepInfo`: the best and mean raw score of
the particles, ESS, the posterior's covariance, α), with the lost-track monitor of
`bevpf_core.localization.recovery` as the judge of "lost":

* **lost** — `patience_frames` frames in a row the monitor finds suspicious (`update_monitor`: the best
  score below its running mean by its margin, the cloud spread beyond `max_spread_m`, or ESS collapsed),
  and at the last of them a collapse: the best score at least `HealthConfig.lost_score_drop_z` running
  stds down, or the spread or the ESS beyond the monitor's limits. A shallower dip that lasts is
  *uncertain*: on the demo's train route_01 a tracked filter (0.4 m spread, 1 m off) saw its best score
  dip 4.4σ for seven frames where the view is ambiguous, while a kidnapped filter's score falls to that
  of unrelated poses (`bevpf robustness health`). It stays lost until `HealthConfig.clear_frames`
  frames in a row look healthy to the monitor again; the reason says since which frame and why.
* **uncertain** — not lost, but this frame is suspicious to the monitor, or the cloud's spread is above
  `uncertain_spread_m`, or the best score is `uncertain_score_drop_z` running stds below its mean, or
  α is below `uncertain_alpha` (the network finds the view unreliable), or ESS is low.
* **tracking** — none of these.
* **idle** — no filter state (not initialised).

`update_health` is a pure function of the configs, the previous `HealthState` and the step: the
console keeps one state per processed frame, so stepping back shows exactly what was shown then.

Convention: spreads in metres (√(σ_x² + σ_y²) of the posterior); score drops in running standard
deviations of the best score (`LostDecision.score_drop_z`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

from bevpf_core.config.localization import HealthConfig, RecoveryConfig
from bevpf_core.filter.particle_filter import StepInfo
from bevpf_core.localization.recovery import FrameHealth, MonitorState, update_monitor

__all__ = ["HEALTH_STATES", "IDLE", "Health", "HealthJudge", "HealthState", "step_health", "update_health"]

HealthName = Literal["idle", "tracking", "uncertain", "lost"]
HEALTH_STATES: tuple[HealthName, ...] = ("idle", "tracking", "uncertain", "lost")


@dataclass(frozen=True)
class Health:
    """The health shown for one frame.

    Attributes:
        state: "idle", "tracking", "uncertain" or "lost".
        reason: why, in a few words ("spread 14.2 m", "score dropped 3.4σ", "lost since frame 120: …").
        frame: the frame it was judged at (None when idle).
        spread_m: the cloud's position std, m (NaN when idle).
        score_drop_z: the best score's drop below its running mean, in running stds (NaN before the
            statistics exist).
        ess_frac: ESS / N after the update (NaN when idle).
        alpha: the likelihood attenuation α, or None when no observation was applied.
    """

    state: HealthName
    reason: str
    frame: int | None = None
    spread_m: float = math.nan
    score_drop_z: float = math.nan
    ess_frac: float = math.nan
    alpha: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN → None)."""

        def clean(value: float | None) -> float | None:
            return None if value is None or not math.isfinite(value) else float(value)

        return {"state": self.state, "reason": self.reason, "frame": self.frame, "spread_m": clean(self.spread_m),
                "score_drop_z": clean(self.score_drop_z), "ess_frac": clean(self.ess_frac), "alpha": clean(self.alpha)}


IDLE = Health("idle", "not initialised")


@dataclass(frozen=True)
class HealthState:
    """What `update_health` carries between frames (immutable).

    Attributes:
        monitor: the lost-track monitor's state.
        lost_since: the frame "lost" was declared at, while it holds (None otherwise).
        lost_reason: the monitor's reason then.
        healthy_run: consecutive healthy frames since "lost" was declared.
        suspicious_run: consecutive frames the monitor found suspicious (its cool-down does not reset it).
    """

    monitor: MonitorState = MonitorState()
    lost_since: int | None = None
    lost_reason: str = ""
    healthy_run: int = 0
    suspicious_run: int = 0


def step_health(info: StepInfo, num_particles: int) -> FrameHealth:
    """The monitor's `FrameHealth` of one filter step (its raw score statistics are in the `StepInfo`)."""
    cov = info.covariance
    spread = math.sqrt(max(float(cov[0, 0]) + float(cov[1, 1]), 0.0))
    ess_frac = info.ess / num_particles if num_particles > 0 else math.nan
    return FrameHealth(score_max=info.score_max, score_mean=info.score_mean, ess_frac=ess_frac, spread_m=spread,
                       updated=info.updated and math.isfinite(info.score_max))


def update_health(config: HealthConfig, recovery: RecoveryConfig, state: HealthState, info: StepInfo | None,
                  frame: int, num_particles: int) -> tuple[HealthState, Health]:
    """Judge one processed frame.

    Args:
        config: the health thresholds.
        recovery: the lost-track monitor's thresholds ("lost" is its verdict).
        state: the state after the previous frame of this initialisation (a fresh `HealthState()` at the
            first frame).
        info: the step's `StepInfo` (None: the method reported none — the frame is judged by nothing).
        frame: the frame's index.
        num_particles: N of the step.

    Returns:
        The new state and the health shown at `frame`.
    """
    if info is None:
        return state, Health("uncertain", "no filter step to judge", frame)
    measured = step_health(info, num_particles)
    monitor, decision = update_monitor(recovery, state.monitor, measured)
    z = decision.score_drop_z
    shown = {"frame": frame, "spread_m": measured.spread_m, "score_drop_z": z, "ess_frac": measured.ess_frac,
             "alpha": info.alpha}
    suspicious_run = state.suspicious_run + 1 if decision.suspicious else 0
    collapse = ((math.isfinite(z) and z >= config.lost_score_drop_z) or measured.spread_m > recovery.max_spread_m
                or (recovery.min_ess_frac > 0 and measured.ess_frac < recovery.min_ess_frac))
    if state.lost_since is None and suspicious_run >= recovery.patience_frames and collapse:
        state = HealthState(monitor, frame, decision.reason, 0, suspicious_run)
    elif state.lost_since is not None:
        run = 0 if decision.suspicious or not measured.updated else state.healthy_run + 1
        state = replace(state, monitor=monitor, healthy_run=run, suspicious_run=suspicious_run)
        if run >= config.clear_frames:
            state = HealthState(monitor, suspicious_run=suspicious_run)
    else:
        state = replace(state, monitor=monitor, suspicious_run=suspicious_run)
    if state.lost_since is not None:
        return state, Health("lost", f"lost since frame {state.lost_since}: {_short(state.lost_reason)}", **shown)
    reasons = []
    if decision.suspicious:
        reasons.append(_short(decision.reason))
    else:
        if math.isfinite(z) and z >= config.uncertain_score_drop_z:
            reasons.append(f"score dropped {z:.1f}σ")
        if measured.spread_m > config.uncertain_spread_m:
            reasons.append(f"spread {measured.spread_m:.1f} m")
    if info.alpha is not None and info.alpha < config.uncertain_alpha:
        reasons.append(f"α {info.alpha:.2f}: the view looks unreliable")
    if config.uncertain_ess_frac > 0 and measured.ess_frac < config.uncertain_ess_frac:
        reasons.append(f"ESS {measured.ess_frac:.2f}·N")
    if not info.updated:
        reasons.append("the observation was not applied")
    if reasons:
        return state, Health("uncertain", "; ".join(reasons), **shown)
    return state, Health("tracking", f"spread {measured.spread_m:.1f} m", **shown)


class HealthJudge:
    """`update_health` along one run of a `RunStepper`: call it with each frame's `FrameResult` in order.

    Attributes:
        states: the state shown at each frame judged; times_s: those frames' log stamps; last: the last `Health`.
    """

    def __init__(self, config: HealthConfig, recovery: RecoveryConfig) -> None:
        self.config, self.recovery = config, recovery
        self.state = HealthState()
        self.states: list[str] = []
        self.times_s: list[float] = []
        self.last: Health = IDLE

    def __call__(self, result: Any) -> Health:
        """Judge the frame of `result` (a `runner.FrameResult`; None: a frame without an estimate)."""
        info = None if result is None else result.step_info
        particles = None if result is None else result.particles
        n = 0 if particles is None else particles.num_particles
        frame = -1 if result is None else int(result.index)
        self.state, self.last = update_health(self.config, self.recovery, self.state, info, frame, n)
        self.states.append(self.last.state)
        self.times_s.append(math.nan if result is None else float(result.timestamp_s))
        return self.last


def _short(reason: str) -> str:
    """The monitor's reason in the badge's words: "score dropped 3.4σ", "spread 24.0 m", "ESS 0.01·N"."""
    parts = []
    for part in reason.split("; "):
        if part.startswith("best score"):
            z = part.rsplit("(z ", 1)[-1].split(")")[0]
            parts.append(f"score dropped {z}σ")
        elif part.startswith("cloud spread"):
            parts.append("spread " + part.removeprefix("cloud spread ").split(" >")[0])
        elif part.startswith("ESS"):
            parts.append(part.split(" <")[0])
        elif part:
            parts.append(part)
    return "; ".join(parts)
