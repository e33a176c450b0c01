"""Baselines: dead reckoning equals `filter.dead_reckoning`, GPS rows are the fixes, the retrieval PF runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.config.schema import FilterConfig
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.filter import ParticleFilter, dead_reckoning
from bevpf_core.localization.baselines import (
    DeadReckoningLocalizer,
    GpsLocalizer,
    RetrievalConfig,
    RetrievalObservationModel,
    bev_global_descriptor,
    quantize_poses,
)
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.runner import run_localization


def test_dead_reckoning_baseline_equals_filter_dead_reckoning(world_map, world_log, tmp_path):
    gt0 = world_log[0].gt_pose_utm
    results = list(run_localization(world_log, world_map, DeadReckoningLocalizer(), gt0, csv_path=tmp_path / "dr.csv"))
    expected = dead_reckoning(torch.from_numpy(world_log.odom_poses), torch.from_numpy(gt0)).numpy()  # UTM, float64
    got = np.stack([r.pose_utm for r in results])
    assert got.shape == expected.shape == (len(world_log), 3)
    np.testing.assert_allclose(got[:, :2], expected[:, :2], atol=1e-6, rtol=0)  # metres, after the local round trip
    np.testing.assert_allclose(np.cos(got[:, 2] - expected[:, 2]), 1.0, atol=1e-12)
    traj = read_csv(tmp_path / "dr.csv")
    np.testing.assert_array_equal(traj.t_s, world_log.timestamps_s)
    np.testing.assert_array_equal(traj.xy, got[:, :2])
    assert np.isnan(traj.extras["ess"]).all() and np.isnan(traj.extras["crop_x"]).all()


def test_gps_baseline_reports_the_fixes(world_map, world_log):
    results = list(run_localization(world_log, world_map, GpsLocalizer(world_map), world_log[0].gt_pose_utm))
    with_fix = [i for i in range(len(world_log)) if world_log[i].gps is not None]
    assert with_fix and [r.index for r in results] == with_fix
    for r in results:
        fix = world_log[r.index].gps
        np.testing.assert_allclose(r.pose_utm[:2], fix.xy_utm, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(r.covariance[:2, :2], fix.cov_xy_m2)
        assert math.isnan(r.covariance[2, 2])


def test_quantize_poses_snaps_to_cells_and_yaw_bins():
    poses = torch.tensor([[0.9, -1.1, 0.0], [1.1, -0.9, 0.2], [3.0, 0.0, math.pi - 0.05], [0.0, 0.0, -math.pi + 0.05]])
    keys = quantize_poses(poses, 2.0, 16)
    assert keys.tolist() == [[0, -1, 0], [1, 0, 1], [2, 0, 8], [0, 0, 8]]  # ±π share bin 8


def test_bev_descriptor_is_unit_and_pools_only_valid_cells():
    g = torch.Generator().manual_seed(0)
    G = torch.randn(1, 4, 8, 8, generator=g)
    C = torch.randn(1, 1, 8, 8, generator=g)
    valid = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    valid[0, 0, 5:, 2:6] = True  # 12 cells
    d, cells = bev_global_descriptor(G, C, valid, max_cells=6)
    assert d.shape == (4,) and float(d.norm()) == pytest.approx(1.0, abs=1e-6)
    assert cells.shape == (6, 2) and all(valid[0, 0, int(r), int(c)] for c, r in cells.tolist())
    G_changed = G.clone()
    G_changed[..., ~valid[0, 0]] = 100.0  # invalid cells do not count
    assert torch.allclose(bev_global_descriptor(G_changed, C, valid, 6)[0], d)


def test_retrieval_particle_filter_runs(tiny_net, world_map, world_log):
    model = RetrievalObservationModel(tiny_net, world_map, config=RetrievalConfig(cell_m=2.0, yaw_bins=16))
    pf = ParticleFilter(FilterConfig(num_particles=64), observation_model=model)
    localizer = ParticleFilterLocalizer(pf, model, torch.Generator().manual_seed(0))
    results = list(run_localization(world_log, world_map, localizer, world_log[0].gt_pose_utm, stop=5))
    assert len(results) == 5
    for r in results:
        assert np.isfinite(r.pose_utm).all() and r.step_info.updated and 1 <= r.ess <= 64 + 1e-6
    assert model.cache.stats.computed < 5  # shares the aerial cache

    # Particles in the same cell and yaw bin get the same score; a key outside the crop scores 0.
    frame = world_log[5]
    gt = np.array([*world_map.utm_to_local(frame.gt_pose_utm[:2]), frame.gt_pose_utm[2]])
    poses = torch.tensor(
        [[gt[0], gt[1], gt[2]], [gt[0] + 0.3, gt[1] - 0.2, gt[2] + 0.05], [gt[0] + 4.0, gt[1], gt[2]],
         [gt[0] + 500.0, gt[1], gt[2]]],
        dtype=torch.float32,
    )
    log_w = torch.log_softmax(torch.tensor([0.0, 0.0, 0.0, -80.0]), 0)
    observation = model.observe(frame, prior_log_weights=log_w)
    scores = model.log_likelihood(poses, observation)
    keys = quantize_poses(poses, 2.0, 16)
    assert keys[0].tolist() == keys[1].tolist() and scores[0] == scores[1]
    assert scores[2] != scores[0] and scores[3] == 0.0
    assert torch.all(scores.abs() <= 1.0 + 1e-6)
    assert model.last.num_outside == 1


def test_bad_retrieval_config_is_an_error():
    with pytest.raises(ValueError, match="cell_m"):
        RetrievalConfig(cell_m=0.0)
    with pytest.raises(ValueError, match="yaw_bins"):
        RetrievalConfig(yaw_bins=0)
