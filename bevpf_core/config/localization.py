"""Configuration of the localization extras beyond the paper: global initialisation, lost-track recovery
and the localisation health shown to the operator.

Used by `bevpf_core.localization.global_init`, `bevpf_core.localization.recovery` and
`bevpf_core.localization.health`; sections `global_init`, `recovery` and `health` of `BevpfConfig`
(`--set recovery.action=spread`, `--set health.uncertain_spread_m=8`).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field

from bevpf_core.config.base import Schema

__all__ = ["GlobalInitConfig", "HealthConfig", "RecoveryConfig"]


class GlobalInitConfig(Schema):
    """Global initialisation: the search over the map and the particles seeded at its modes."""

    yaw_bins: int = Field(72, ge=4, description="Heading bins R of the correlation search (72: 5° apart).")
    top_k: int = Field(8, ge=1, description="Modes kept after non-maximum suppression.")
    nms_radius_m: float = Field(10.0, gt=0, description="Modes closer than this to a better one are dropped.")
    refine_xy_m: float = Field(
        1.2, ge=0, description="Half-width of the exact-score grid search around each mode, per axis (0: none)."
    )
    refine_steps: int = Field(5, ge=1, description="Grid points per axis (x, y, θ) of that refinement.")
    search_stride: int = Field(
        2, ge=1, description="Feature pixels between the correlation's candidate positions (2: 4× fewer, ~8× faster on CPU; the "
        "refinement then spans at least one coarse pixel)."
    )
    num_particles: int | None = Field(
        None, gt=0, description="Particles seeded at the modes; None: the filter's `num_particles`."
    )
    sigma_xy_m: float = Field(1.5, ge=0, description="Std of the seeded particles around a mode, per axis.")
    sigma_yaw_rad: float = Field(math.radians(5.0), ge=0, description="Std of their headings.")
    mode_temperature: float | None = Field(
        None, gt=0, description="Particles per mode ∝ softmax(score / T); None: the same count for every mode."
    )
    tile_px: int | None = Field(
        None, gt=0, description="Side of the tiles the map is encoded in (map pixels); None: the network's crop."
    )
    overlap_px: int = Field(64, ge=0, description="Overlap of neighbouring tiles (map pixels).")
    frames: int = Field(
        3, ge=1, description="Frames the search uses at start-up (`--init global`), joined by their odometry."
    )


class RecoveryConfig(Schema):
    """Lost-track detection (`LostTrackMonitor`) and recovery (`RecoveringLocalizer`)."""

    warmup_frames: int = Field(5, ge=1, description="Frames that only feed the running statistics (no decisions).")
    baseline_rate: float = Field(0.1, gt=0, le=1, description="EMA rate of the best score's running mean and variance.")
    score_drop_z: float = Field(3.0, gt=0, description="Suspicious: best score below the running mean by this many stds…")
    min_score_drop: float = Field(0.1, ge=0, description="…and by at least this much (raw score units).")
    min_score_std: float = Field(0.02, gt=0, description="Floor of the running std of the best score.")
    min_ess_frac: float = Field(0.0, ge=0, le=1, description="Suspicious: ESS below this fraction of N (0: off).")
    max_spread_m: float = Field(20.0, gt=0, description="Suspicious: position std of the cloud (√(σ_x² + σ_y²)) above this.")
    patience_frames: int = Field(3, ge=1, description="Consecutive suspicious frames that declare the track lost.")
    cooldown_frames: int = Field(
        10, ge=0, description="Frames after a recovery that do not count towards the next alarm (it settles)."
    )
    action: Literal["global", "spread", "none"] = Field(
        "global",
        description="'global': particles at global-search modes; 'spread': around the estimate, σ large; "
        "'none': detect and report only.",
    )
    reinject_frac: float = Field(0.5, gt=0, le=1, description="Share of the N particles replaced on recovery.")
    search_radius_m: float | None = Field(
        None, gt=0, description="'global': search within this distance of the estimate; None: the whole map."
    )
    search_frames: int = Field(3, ge=1, description="'global': the last frames (with odometry) the search uses.")
    spread_sigma_xy_m: float = Field(30.0, gt=0, description="'spread': position std around the estimate.")
    spread_sigma_yaw_rad: float = Field(math.radians(30.0), ge=0, description="'spread': heading std.")


class HealthConfig(Schema):
    """The localisation health (`health.update_health`): tracking, uncertain or lost, from what the filter
    knows. "lost" takes `RecoveryConfig.patience_frames` frames in a row the lost-track monitor finds
    suspicious (score drop, spread, ESS) and, for a score drop, a collapse (`lost_score_drop_z`); the
    other thresholds say when a frame that is not lost is only "uncertain", and how many healthy frames
    clear "lost"."""

    uncertain_spread_m: float = Field(
        5.0, gt=0, allow_inf_nan=False, description="Uncertain: the cloud's position std (√(σ_x² + σ_y²)) above this."
    )
    uncertain_score_drop_z: float = Field(
        2.0, gt=0, allow_inf_nan=False, description="Uncertain: the best score this many running stds below its mean."
    )
    uncertain_alpha: float = Field(
        0.2, ge=0, le=1, allow_inf_nan=False,
        description="Uncertain: the likelihood attenuation α below this (the network finds the view unreliable).",
    )
    uncertain_ess_frac: float = Field(
        0.0, ge=0, le=1, allow_inf_nan=False, description="Uncertain: ESS below this fraction of N (0: off)."
    )
    lost_score_drop_z: float = Field(
        5.0, gt=0, allow_inf_nan=False,
        description="Lost by the score needs a collapse: the best score this many running stds below its mean (a "
        "shallower dip that lasts the monitor's patience is 'uncertain'); a spread beyond recovery.max_spread_m or "
        "an ESS collapse is lost as it is.",
    )
    clear_frames: int = Field(
        5, ge=1, description="Lost: consecutive frames the monitor finds healthy before the state leaves 'lost'."
    )
