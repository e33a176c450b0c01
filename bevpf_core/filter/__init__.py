"""The particle filter over SE(2) poses (docs/design.md §2; its defaults: §3.1).

Layers: `particles` (the immutable weighted set), `motion` (prediction), `observation` (what the
filter needs from an observation model), `resampling` (plain `log_weights -> indices` functions),
`particle_filter` (one pure `step`), `dead_reckoning` (the odometry-only baseline) and `simulation`
(a 2-D world with an exact likelihood, for tests and the demo).

Usage::

    from bevpf_core.filter import ParticleFilter
    pf = ParticleFilter(config.filter, "cpu", observation_model=model)
    state = pf.init(start_pose, generator)
    state, info = pf.step(state, odometry_increment, observation, generator)
"""

from bevpf_core.filter.dead_reckoning import dead_reckoning, integrate_increments, odometry_increments
from bevpf_core.filter.motion import motion_noise_sigma, push_motion, sample_motion
from bevpf_core.filter.observation import ObservationModel, attenuation, ema_update
from bevpf_core.filter.particle_filter import (
    FilterState,
    LikelihoodUpdate,
    ParticleFilter,
    StepInfo,
    apply_log_likelihood,
)
from bevpf_core.filter.particles import ParticleSet, normalize_log_weights
from bevpf_core.filter.resampling import apply_jitter, effective_sample_size, systematic_resample

__all__ = [
    "FilterState",
    "LikelihoodUpdate",
    "ObservationModel",
    "ParticleFilter",
    "ParticleSet",
    "StepInfo",
    "apply_jitter",
    "apply_log_likelihood",
    "attenuation",
    "dead_reckoning",
    "effective_sample_size",
    "ema_update",
    "integrate_increments",
    "motion_noise_sigma",
    "normalize_log_weights",
    "odometry_increments",
    "push_motion",
    "sample_motion",
    "systematic_resample",
]
