"""The robustness experiments' bookkeeping: when a trial counts as recovered or settled, and the summaries
(the experiments themselves run end to end in tests/app/test_cli_robustness.py); global initialisation
in GPS-like regions, the kidnap's move of the particles and the search-time benchmark on the test world."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from bevpf_core.config import BevpfConfig
from bevpf_core.localization.global_init import GlobalInitConfig
from bevpf_core.localization.robustness import (
    GlobalInitSpec,
    GlobalInitTrial,
    KidnapSpec,
    KidnapTrial,
    RobustnessWorld,
    gps_like_region,
    recovery_frame,
    run_global_init,
    settle_frame,
    summarize_global_init,
    summarize_kidnap,
)
from bevpf_core.localization.robustness_report import write_global_init_report
from bevpf_core.localization.search_bench import run_search_bench, write_search_bench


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


def test_a_gps_like_region_is_the_fix_3_sigma_disc_and_holds_the_truth_as_often_as_it_should():
    truth = np.array([10.0, -20.0])
    region = gps_like_region(truth, np.array([30.0, -40.0]), 300.0)
    assert region.kind == "disc" and region.radius_m == pytest.approx(300.0) and region.center_xy == (40.0, -60.0)
    rng = np.random.default_rng(0)
    n = 4000
    inside = sum(bool(gps_like_region(truth, rng.normal(0.0, 100.0, 2), 300.0).contains(torch.tensor(truth)))
                 for _ in range(n))
    # P(‖N(0, σ²I)‖ ≤ 3σ) = 1 − e^(−4.5) = 0.9889; binomial std over n = 4000 draws: 0.0017.
    assert abs(inside / n - (1 - math.exp(-4.5))) < 4 * math.sqrt(0.0111 * 0.9889 / n)
    with pytest.raises(ValueError, match="region_radius_m must be a finite number > 0"):
        GlobalInitSpec(region_radius_m=0.0)


@pytest.fixture(scope="module")
def region_world(world, tiny_net):
    return RobustnessWorld.open(world, tiny_net, splits=["train"], whole_maps=False)


def test_global_init_in_regions_encodes_only_their_tiles(region_world, tiny_net, world_log, tmp_path):
    config = BevpfConfig.model_validate({"filter": {"num_particles": 32}})
    search = GlobalInitConfig(yaw_bins=12, top_k=3)
    spec = GlobalInitSpec(frame_counts=(1, 2), starts_per_route=2, horizon_frames=3, region_radius_m=40.0)
    with pytest.raises(ValueError, match="whole-map global-init trials need the whole maps' features"):
        run_global_init(region_world, GlobalInitSpec(frame_counts=(1,), horizon_frames=3), config, search)
    report = run_global_init(region_world, spec, config, search)
    trials = report.trials
    assert [(t.start, t.frames) for t in trials] == [(0, 1), (0, 2), (31, 1), (31, 2)]
    for t in trials:
        assert t.region["kind"] == "disc" and t.region["radius_m"] == pytest.approx(40.0)
        assert 0.0 < t.searched_km2 <= math.pi * 0.04**2 * 1.05 and len(t.errors_m) == 3 - t.frames + 1
    # One prior per start, the same for every K: the fix lies at the same offset from the reference frame's truth.
    geomap = region_world.views["aerial"].geomap
    offsets = [np.array(t.region["center_xy"]) - geomap.utm_to_local(world_log[t.ref_frame].gt_pose_utm[:2])
               for t in trials]
    np.testing.assert_allclose(offsets[0], offsets[1])
    np.testing.assert_allclose(offsets[2], offsets[3])
    assert np.hypot(*offsets[0]) > 0 and not np.allclose(offsets[0], offsets[2])
    tiles = region_world.views["aerial"].tiles
    assert 0 < tiles.stats.computed < tiles.tile_grid[0] * tiles.tile_grid[1]
    assert trials[1].tiles_encoded < trials[0].tiles_encoded  # the second K reuses the first one's tiles
    # The searches' tiles, and a few more for the filter's wide windows (footprints of the spread cloud
    # reach a little beyond a search's margin).
    assert sum(t.tiles_encoded for t in trials) <= tiles.stats.computed <= sum(t.tiles_encoded for t in trials) + 8
    assert report.map_encode_s == pytest.approx(tiles.stats.compute_s)
    written = write_global_init_report(report, tmp_path, plot=False)
    text = written["global_init.md"].read_text()
    assert "a 40 m disc: the 3σ disc of a GPS-like fix drawn around the truth with σ = 13 m" in text
    assert "| km² searched (median) |" in text
    data = json.loads(written["global_init.json"].read_text())
    assert data["spec"]["region_radius_m"] == 40.0 and data["trials"][0]["region"]["kind"] == "disc"


def test_a_kidnap_moves_every_particle_by_the_offset(region_world, world_log):
    route = region_world.routes[0]
    config = BevpfConfig.model_validate({"filter": {"num_particles": 32}})
    stepper = region_world.stepper(route, world_log, config, 0, recovery=False)
    localizer = stepper.localizer
    stepper.start(0, world_log[0].gt_pose_utm)
    before = localizer.state.particles
    localizer.shift_particles(np.array([30.0, -40.0]))
    after = localizer.state.particles
    torch.testing.assert_close(after.poses - before.poses, torch.tensor([30.0, -40.0, 0.0]).expand_as(before.poses))
    assert torch.equal(after.log_weights, before.log_weights)
    moved = stepper.step()  # the filter believes the robot 50 m from where its images are
    assert np.hypot(*(moved.pose_utm[:2] - world_log[1].gt_pose_utm[:2])) > 30.0
    with pytest.raises(ValueError, match="finite"):
        localizer.shift_particles(np.array([math.nan, 0.0]))


def test_the_search_bench_times_first_and_repeated_searches(region_world, tiny_net, world_log, tmp_path):
    geomap = region_world.views["aerial"].geomap
    bench = run_search_bench(tiny_net, geomap, [world_log[i] for i in (3, 4)], radius_m=20.0, places=3,
                             search=GlobalInitConfig(yaw_bins=8, top_k=2), map_path="aerial.tif")
    assert len(bench.places) == 3 and bench.frames == 2 and bench.map_km2 == pytest.approx(0.04, rel=0.01)
    first = bench.places[0]
    assert first.center_local_xy == (0.0, 0.0) and first.tiles_encoded > 0
    assert first.searched_km2 == pytest.approx(math.pi * 20.0**2 / 1e6, rel=0.1)
    for place in bench.places:
        assert place.cold_s > 0 and place.warm_s > 0 and place.cold_cpu_s > 0
        assert set(place.stages_s) == {"features", "correlation", "refine", "total"}
    assert bench.peak_rss_mb >= bench.rss_before_mb > 0
    summary = bench.summary
    assert summary["cold_s_per_km2"] == pytest.approx(
        float(np.median([t.cold_s / t.searched_km2 for t in bench.places])))
    written = write_search_bench(bench, tmp_path, command="bevpf robustness global-init --bench-map aerial.tif")
    text = written["search_bench.md"].read_text()
    assert "# Global search in a 20 m-radius region of a 0.04 km² map" in text and "Peak resident set" in text
    assert json.loads(written["search_bench.json"].read_text())["summary"]["tiles_encoded"] > 0
