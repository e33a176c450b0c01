"""The localisation health: tracking / uncertain / lost from the filter's own statistics (a pure function)."""

from __future__ import annotations

import math

import torch

from bevpf_core.config.localization import HealthConfig, RecoveryConfig
from bevpf_core.filter.particle_filter import StepInfo
from bevpf_core.localization.health import HealthState, update_health

N = 128


def step(score_max: float, spread_m: float = 0.5, alpha: float | None = 0.9, ess: float = 60.0,
         updated: bool = True) -> StepInfo:
    var = spread_m**2 / 2
    return StepInfo(step=1, timestamp_s=0.0, predicted=True, updated=updated, ess=ess, ess_threshold=0.3 * N,
                    resampled=False, alpha=alpha, sigma2=0.1, sigma2_ema=0.1, motion_sigma=None,
                    estimate=torch.zeros(3, dtype=torch.float64),
                    covariance=torch.diag(torch.tensor([var, var, 0.01], dtype=torch.float64)),
                    score_max=score_max, score_mean=score_max / 2)


def run(scores, spreads=None, config=HealthConfig(), recovery=RecoveryConfig()):
    state, shown = HealthState(), []
    for k, score in enumerate(scores):
        spread = 0.5 if spreads is None else spreads[k]
        state, health = update_health(config, recovery, state, step(score, spread), k, N)
        shown.append(health)
    return shown


def test_steady_scores_track_and_a_collapse_is_lost_within_patience_then_clears():
    steady = [0.40 + 0.01 * math.sin(k) for k in range(20)]
    shown = run(steady + [0.05] * 6 + [0.40] * 8)
    assert {h.state for h in shown[:20]} == {"tracking"}
    assert shown[20].state == "uncertain" and "score dropped" in shown[20].reason
    first_lost = next(k for k, h in enumerate(shown) if h.state == "lost")
    assert first_lost == 20 + RecoveryConfig().patience_frames - 1
    assert shown[first_lost].reason.startswith(f"lost since frame {first_lost}: score dropped")
    # Lost holds until clear_frames healthy frames in a row.
    back = [h.state for h in shown[26:]]
    assert back[:HealthConfig().clear_frames - 1] == ["lost"] * (HealthConfig().clear_frames - 1)
    assert back[HealthConfig().clear_frames - 1] == "tracking"


def test_a_wide_cloud_or_an_unreliable_view_is_uncertain_and_a_huge_cloud_is_lost():
    scores = [0.4] * 12
    spreads = [0.5] * 6 + [8.0] * 2 + [25.0] * 4
    shown = run(scores, spreads)
    assert shown[6].state == "uncertain" and shown[6].reason == "spread 8.0 m"
    assert shown[-1].state == "lost" and "spread 25.0 m" in shown[-1].reason
    state, health = update_health(HealthConfig(), RecoveryConfig(), HealthState(), step(0.4, alpha=0.05), 0, N)
    assert health.state == "uncertain" and "α 0.05" in health.reason
    state, health = update_health(HealthConfig(), RecoveryConfig(), HealthState(), None, 3, N)
    assert health.state == "uncertain"


def test_the_thresholds_are_config():
    shown = run([0.4] * 8, [6.0] * 8, config=HealthConfig(uncertain_spread_m=10.0))
    assert {h.state for h in shown} == {"tracking"}
    as_json = shown[-1].to_dict()
    assert as_json["state"] == "tracking" and as_json["spread_m"] == 6.0 and as_json["frame"] == 7


def test_a_shallow_dip_that_lasts_is_uncertain_not_lost():
    # Noisy steady scores (std ≈ 0.028), then seven frames 0.12 down: past the monitor's margin (suspicious) but
    # only ~4σ — an ambiguous view, not a collapse — then back.
    steady = [0.40 + 0.04 * math.sin(1.7 * k) for k in range(30)]
    shown = run(steady + [0.40 - 0.12] * 7 + steady[:10])
    assert "lost" not in {h.state for h in shown}, [(h.state, h.reason) for h in shown[28:40]]
    assert {h.state for h in shown[30:37]} == {"uncertain"}
    assert shown[-1].state == "tracking"
