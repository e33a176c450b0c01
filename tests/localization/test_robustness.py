"""The robustness experiments' bookkeeping: when a trial counts as recovered or settled, and the summaries
(the experiments themselves run end to end in tests/app/test_cli_robustness.py)."""

from __future__ import annotations

import math

import pytest

from bevpf_core.localization.robustness import (
    GlobalInitSpec,
    GlobalInitTrial,
    KidnapSpec,
    KidnapTrial,
    recovery_frame,
    settle_frame,
    summarize_global_init,
    summarize_kidnap,
)


def test_recovery_frame_needs_the_error_to_hold_below_the_radius():
    errors = [0.5, 50.0, 40.0, 3.0, 9.0, 2.0, 1.0, 1.0, 0.5, 0.4]
    #         kidnap^    one frame below (3.0) does not count; from index 5 on it holds
    assert recovery_frame(errors, after=0, within=8, hold=3, success_m=5.0) == 5
    assert recovery_frame(errors, after=0, within=4, hold=3, success_m=5.0) is None  # not within 4 frames
    assert recovery_frame(errors, after=0, within=8, hold=1, success_m=5.0) == 3
    assert recovery_frame(errors[:7], after=0, within=8, hold=5, success_m=5.0) == 5  # the end of the run holds
    assert recovery_frame([1.0, 60.0, 60.0], after=0, within=10, hold=2, success_m=5.0) is None


def test_settle_frame():
    assert settle_frame([300.0, 20.0, 4.0, 6.0, 1.0, 0.5], 5.0) == 4
    assert settle_frame([1.0, 2.0], 5.0) == 0
    assert settle_frame([1.0, 9.0], 5.0) is None


def gi_trial(split: str, k: int, top: float, after_k: float, horizon: float, errors: list[float]) -> GlobalInitTrial:
    return GlobalInitTrial(route="r", split=split, start=0, frames=k, ref_frame=k - 1, search_s=2.0,
                           top_mode_error_m=top, mode_rank=0 if top < 5 else None, num_modes=8,
                           error_after_k_m=after_k, heading_error_after_k_deg=1.0, error_horizon_m=horizon,
                           heading_error_horizon_deg=1.0, errors_m=errors, filter_s=1.0)


def test_summarize_global_init_per_split_and_frame_count():
    spec = GlobalInitSpec(frame_counts=(1, 3), horizon_frames=4)
    trials = [
        gi_trial("seen_test", 1, 1.0, 200.0, 0.5, [200.0, 10.0, 0.5, 0.5]),
        gi_trial("unseen_test", 1, 300.0, 250.0, 280.0, [250.0, 260.0, 270.0, 280.0]),
        gi_trial("unseen_test", 3, 0.8, 3.0, 0.4, [3.0, 0.4]),
    ]
    rows = {(r["split"], r["frames"]): r for r in summarize_global_init(trials, spec)}
    assert set(rows) == {("seen_test", 1), ("unseen_test", 1), ("unseen_test", 3), ("all", 1), ("all", 3)}
    assert rows[("all", 1)]["trials"] == 2 and rows[("all", 1)]["top_mode_within"] == 0.5
    assert rows[("all", 1)]["within_horizon"] == 0.5 and rows[("all", 1)]["median_settle_frames"] == 2
    assert rows[("unseen_test", 3)]["within_after_k"] == 1.0 and rows[("unseen_test", 3)]["median_settle_frames"] == 0
    assert math.isnan(rows[("unseen_test", 1)]["median_settle_frames"])  # never settled


def kidnap_trial(split: str, on: bool, recovered: bool, frames: int | None, detect: int | None) -> KidnapTrial:
    events = [] if detect is None else [{"frame_index": 100 + detect, "action": "global" if on else "none",
                                         "search_s": 3.0}]
    return KidnapTrial(route="r", split=split, kidnap_frame=100, recovery=on, jump_xy_m=[30.0, 40.0], first_frame=80,
                       errors_m=[0.5] * 21 + [50.0] * 10, error_before_m=0.5, recovered=recovered,
                       recover_frames=frames, recover_log_s=None if frames is None else frames / 3,
                       recover_wall_s=None if frames is None else 2.0 * frames, detect_frames=detect,
                       false_alarms=0, events=events, wall_s=10.0)


def test_summarize_kidnap_per_split_and_arm():
    trials = [
        kidnap_trial("seen_test", True, True, 6, 3),
        kidnap_trial("seen_test", True, False, None, 3),
        kidnap_trial("seen_test", False, False, None, 4),
        kidnap_trial("seen_test", False, False, None, None),
    ]
    on, off = summarize_kidnap(trials)
    assert (on["recovery"], off["recovery"]) == ("on", "off")
    assert on["recovered"] == 0.5 and on["median_recover_frames"] == 6 and on["median_recover_log_s"] == 2.0
    assert on["detected"] == 1.0 and on["median_detect_frames"] == 3 and on["median_search_s"] == 3.0
    assert off["recovered"] == 0.0 and math.isnan(off["median_recover_frames"]) and off["detected"] == 0.5
    assert math.isnan(off["median_search_s"])  # detection only: no search


def test_specs_reject_bad_values():
    with pytest.raises(ValueError, match="exceeds the horizon"):
        GlobalInitSpec(frame_counts=(1, 40), horizon_frames=30)
    with pytest.raises(ValueError, match="must be ≥ 1"):
        GlobalInitSpec(frame_counts=(0,))
    with pytest.raises(ValueError, match="jump_m and success_m must be positive"):
        KidnapSpec(jump_m=0.0)
