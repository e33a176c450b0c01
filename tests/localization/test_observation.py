"""The learned observation model: crop centring, zero scores outside the crop, inputs, σ²."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.config.schema import FilterConfig
from bevpf_core.filter import ParticleFilter
from bevpf_core.localization.observation import LearnedObservationModel, prepare_ground_input, representative_pose


def _gt_local(frame, geomap) -> np.ndarray:
    return np.array([*geomap.utm_to_local(frame.gt_pose_utm[:2]), frame.gt_pose_utm[2]])


def test_particles_outside_the_crop_score_exactly_zero(tiny_net, world_map, world_log):
    model = LearnedObservationModel(tiny_net, world_map, cache_policy="per_frame")
    frame = world_log[5]
    gt = _gt_local(frame, world_map)
    g = torch.Generator().manual_seed(0)
    inliers = torch.tensor(gt, dtype=torch.float32) + torch.randn(24, 3, generator=g) * torch.tensor([1.0, 1.0, 0.1])
    crop_side_m = tiny_net.config.aerial_crop_px * world_map.res_m_per_px
    far = crop_side_m / 2 + tiny_net.bev_hw[0] * world_map.res_m_per_px * 1.5  # footprint wholly outside
    offsets = torch.tensor([[far, 0.0], [-far, 0.0], [0.0, far], [0.0, -far], [far, far], [-far, far]])
    outliers = torch.cat([inliers[:6, :2] + offsets, inliers[:6, 2:]], dim=1)
    poses = torch.cat([inliers, outliers])
    # The outliers carry (almost) no weight, so the crop is centred on the inliers.
    log_w = torch.cat([torch.zeros(24), torch.full((6,), -80.0)])
    observation = model.observe(frame, prior_log_weights=torch.log_softmax(log_w, 0))
    scores = model.log_likelihood(poses, observation)

    assert scores.shape == (30,) and scores.dtype == torch.float32
    assert torch.all(scores[24:] == 0.0)
    assert torch.all(scores[:24] != 0.0)
    assert torch.all(scores.abs() <= 1.0)
    record = model.last
    assert record.num_outside == 6 and record.aerial_computed
    # per_frame centres the crop on the weighted mean, snapped to the 16-px phase grid (≤ 2.4 m per axis).
    mean_xy = inliers[:, :2].double().mean(0).numpy()
    half_phase_m = model.cache.phase_px * world_map.res_m_per_px / 2
    assert np.all(np.abs(record.crop_center_local_xy - mean_xy) <= half_phase_m + 1e-9)


def test_representative_pose_is_the_weighted_circular_mean():
    poses = torch.tensor([[0.0, 0.0, math.pi - 0.1], [2.0, 4.0, -math.pi + 0.1], [100.0, 100.0, 0.0]])
    log_w = torch.log(torch.tensor([0.5, 0.5, 1e-30]))
    pose = representative_pose(poses, log_w)
    assert pose[:2] == pytest.approx([1.0, 2.0], abs=1e-6)
    assert abs(math.remainder(pose[2] - math.pi, 2 * math.pi)) < 1e-6  # the ±π seam, not 0
    uniform = representative_pose(poses[:2])
    assert uniform[:2] == pytest.approx([1.0, 2.0])
    with pytest.raises(ValueError, match="prior_log_weights has shape"):
        representative_pose(poses, torch.zeros(2))


def test_ground_input_is_resized_with_scaled_intrinsics(world_log):
    frame = world_log[0]
    height, width = frame.rgb.shape[:2]
    ground = prepare_ground_input(frame, 64, "cpu")
    assert ground.rgb.shape == (1, 3, 64, 64) and ground.rgb.dtype == torch.float32
    assert 0.0 <= float(ground.rgb.min()) and float(ground.rgb.max()) <= 1.0
    assert ground.depth_m.shape == (1, 64, 64)
    K = ground.K[0].double().numpy()
    assert K[0, 0] == pytest.approx(frame.K[0, 0] * 64 / width)
    assert K[1, 1] == pytest.approx(frame.K[1, 1] * 64 / height)
    assert K[0, 2] == pytest.approx((frame.K[0, 2] + 0.5) * 64 / width - 0.5)
    assert torch.allclose(ground.T_robot_camera[0].double(), torch.from_numpy(frame.T_robot_camera))


def test_the_model_drives_the_particle_filter(tiny_net, world_map, world_log):
    model = LearnedObservationModel(tiny_net, world_map)
    pf = ParticleFilter(FilterConfig(num_particles=64), observation_model=model)
    g = torch.Generator().manual_seed(1)
    frame = world_log[0]
    state = pf.init(_gt_local(frame, world_map), g, timestamp_s=frame.timestamp_s)
    observation = model.observe(frame, prior_log_weights=state.particles.log_weights)
    assert observation.sigma2 == pytest.approx(math.exp(float(observation.bev.log_sigma2[0])))
    assert model.uncertainty(observation) > 0
    state, info = pf.step(state, None, observation, g, timestamp_s=frame.timestamp_s)
    assert info.updated and not info.degenerate
    assert 0 < info.alpha <= 1 and info.sigma2 == observation.sigma2
    assert torch.isfinite(state.particles.log_weights).all()
