"""The simulated world, its exact likelihood, and the filter against dead reckoning over 1 km."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from bevpf_core.config import FilterConfig
from bevpf_core.filter import ObservationModel, dead_reckoning, odometry_increments
from bevpf_core.filter.simulation import (
    RangeBearingModel,
    SimulationConfig,
    make_world,
    position_rmse,
    run_simulation,
)
from bevpf_core.geometry import se2

SEEDS = [0, 1, 2, 3, 4]
SHORT = SimulationConfig(distance_m=120.0)


@pytest.fixture(scope="module")
def worlds():
    return {seed: make_world(seed) for seed in SEEDS}


def test_world_is_a_curvy_kilometre_with_drifting_odometry(worlds):
    for seed, w in worlds.items():
        assert 1000.0 <= w.distance_m < 1003.0
        steps = np.hypot(*np.diff(w.gt_poses[:, :2], axis=0).T)
        assert steps.sum() == pytest.approx(w.distance_m, rel=1e-3)  # chords of gentle arcs ≈ arc length
        total_turn = np.abs(se2.wrap_angle(torch.from_numpy(np.diff(w.gt_poses[:, 2]))).numpy()).sum()
        assert total_turn > 2 * math.pi, f"seed {seed}: path turns only {total_turn:.1f} rad"
        dr = dead_reckoning(torch.from_numpy(w.odom_poses), torch.from_numpy(w.gt_poses[0])).numpy()
        final_drift = np.hypot(*(dr[-1, :2] - w.gt_poses[-1, :2]))
        assert final_drift >= 0.05 * w.distance_m, f"seed {seed}: dead reckoning drifts only {final_drift:.1f} m"
        visible = np.array([len(o.landmark_ids) for o in w.observations])
        assert visible.mean() >= 3.0 and visible.min() >= 0


def test_odometry_error_is_a_few_percent_per_step(worlds):
    w = worlds[0]
    true_inc = odometry_increments(torch.from_numpy(w.gt_poses)).numpy()
    odom_inc = odometry_increments(torch.from_numpy(w.odom_poses)).numpy()
    rel = np.abs(odom_inc[:, 0] - true_inc[:, 0]) / true_inc[:, 0]
    assert 0.01 < np.median(rel) < 0.1


def test_range_bearing_log_likelihood_is_the_gaussian_density(worlds):
    w = worlds[1]
    model = RangeBearingModel(torch.from_numpy(w.landmarks_xy), 0.5, 0.05)
    assert isinstance(model, ObservationModel)
    obs = w.observations[100]
    poses = torch.from_numpy(w.gt_poses[[100, 200]]) + torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.05]],
                                                                    dtype=torch.float64)
    ll = model.log_likelihood(poses, obs).numpy()
    for k, pose in enumerate(poses.numpy()):
        lm = w.landmarks_xy[obs.landmark_ids.numpy()]
        exp_r = np.hypot(*(lm - pose[:2]).T)
        exp_b = np.arctan2(lm[:, 1] - pose[1], lm[:, 0] - pose[0]) - pose[2]
        res_b = np.angle(np.exp(1j * (obs.bearings_rad.numpy() - exp_b)))
        expected = norm.logpdf(obs.ranges_m.numpy(), exp_r, 0.5).sum() + norm.logpdf(res_b, 0.0, 0.05).sum()
        assert ll[k] == pytest.approx(expected, rel=1e-10)
    assert model.uncertainty(obs) is None
    empty = type(obs)(obs.landmark_ids[:0], obs.ranges_m[:0], obs.bearings_rad[:0])
    assert model.log_likelihood(poses, empty).tolist() == [0.0, 0.0]


def test_position_rmse():
    truth = np.zeros((4, 3))
    est = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    assert position_rmse(est, truth) == pytest.approx(math.sqrt(50 / 4))


@pytest.mark.slow
def test_filter_beats_dead_reckoning_five_fold_over_one_kilometre(worlds):
    for seed, w in worlds.items():
        r = run_simulation(seed, world=w)
        print(f"seed {seed}: filter ATE {r.filter_ate_m:.2f} m, dead reckoning ATE {r.dead_reckoning_ate_m:.1f} m, "
              f"{r.distance_m:.0f} m, {r.ms_per_step:.2f} ms/step")
        assert r.filter_ate_m <= r.dead_reckoning_ate_m / 5, seed
        assert r.num_degenerate == 0
        assert r.filter_poses.shape == w.gt_poses.shape and np.isfinite(r.filter_poses).all()


def test_run_is_reproducible_and_runs_on_device(device):
    a = run_simulation(7, sim_config=SHORT, device=device)
    b = run_simulation(7, sim_config=SHORT, device=device)
    np.testing.assert_array_equal(a.filter_poses, b.filter_poses)
    assert a.device.startswith(device.type)
    assert a.filter_ate_m < 2.0 and a.dead_reckoning_ate_m > 0
    # The 'authors' motion noise variant localises too.
    c = run_simulation(7, sim_config=SHORT, filter_config=FilterConfig(motion_noise="authors"), device=device)
    assert c.filter_ate_m < 2.0
