"""RunStepper: step, checkpoint and restore exactly, re-initialise, live filter parameters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevpf_core.config.schema import FilterConfig
from bevpf_core.filter import ParticleFilter
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.localization.baselines import DeadReckoningLocalizer
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.observation import LearnedObservationModel
from bevpf_core.localization.runner import RunStepper, run_localization


def _localizer(net, geomap, n=32, seed=0, **filter_values):
    model = LearnedObservationModel(net, geomap)
    pf = ParticleFilter(FilterConfig(num_particles=n, **filter_values), observation_model=model)
    return ParticleFilterLocalizer(pf, model, torch.Generator().manual_seed(seed))


def _same(a, b):
    """Two FrameResults of the same frame hold bit-identical filter outputs."""
    assert a.index == b.index
    torch.testing.assert_close(a.particles.poses, b.particles.poses, rtol=0, atol=0)
    torch.testing.assert_close(a.particles.log_weights, b.particles.log_weights, rtol=0, atol=0)
    np.testing.assert_array_equal(a.pose_utm, b.pose_utm)
    assert a.ess == b.ess and a.alpha == b.alpha


def test_stepping_back_to_a_checkpoint_replays_the_same_frames_exactly(tiny_net, world_map, world_log):
    stepper = RunStepper(world_log, world_map, _localizer(tiny_net, world_map))
    stepper.start(0, world_log[0].gt_pose_utm)
    stepper.step()
    mark = stepper.checkpoint()
    ahead = [stepper.step() for _ in range(4)]
    assert stepper.index == 5 and ahead[-1].index == 5
    assert all(r.observation is not None and r.observation.bev.G.ndim == 4 for r in ahead)

    stepper.restore(mark)
    assert stepper.index == 1 and stepper.last is mark.result
    replay = [stepper.step() for _ in range(4)]
    for a, b in zip(ahead, replay, strict=True):
        _same(a, b)


def test_run_localization_is_the_stepper_driven_to_the_end(tiny_net, world_map, world_log):
    init = world_log[0].gt_pose_utm
    via_runner = list(run_localization(world_log, world_map, _localizer(tiny_net, world_map), init, stop=5))
    stepper = RunStepper(world_log, world_map, _localizer(tiny_net, world_map))
    via_stepper = [stepper.start(0, init)] + [stepper.step() for _ in range(4)]
    for a, b in zip(via_runner, via_stepper, strict=True):
        _same(a, b)


def test_start_takes_a_spread_and_rejects_poses_outside_the_map(tiny_net, world_map, world_log):
    stepper = RunStepper(world_log, world_map, _localizer(tiny_net, world_map, n=2000))
    gt = world_log[3].gt_pose_utm
    first = stepper.start(3, gt, sigma_xy_m=10.0, sigma_yaw_rad=0.0)
    assert stepper.index == 3 and first.index == 3
    # Drawn with σ = 10 m (the update reweights, but the cloud's spread is the drawn one).
    std_xy = first.particles.poses[:, :2].std(dim=0)
    assert torch.all((std_xy > 8.5) & (std_xy < 11.5)), std_xy
    with pytest.raises(ValueError, match="outside the map"):
        stepper.start(3, gt + np.array([1e4, 0.0, 0.0]))
    with pytest.raises(IndexError, match="outside the log"):
        stepper.start(len(world_log), gt)
    with pytest.raises(ValueError, match="finite"):
        stepper.start(0, np.array([gt[0], np.nan, 0.0]))


def test_step_needs_a_start_and_stops_at_the_end(tiny_net, world_map, world_log):
    stepper = RunStepper(world_log, world_map, DeadReckoningLocalizer())
    with pytest.raises(RuntimeError, match="before start"):
        stepper.step()
    last = len(world_log) - 1
    stepper.start(last - 1, world_log[last - 1].gt_pose_utm)
    assert not stepper.at_end
    stepper.step()
    assert stepper.at_end
    with pytest.raises(RuntimeError, match="last"):
        stepper.step()
    with pytest.raises(ValueError, match="particle-filter"):
        stepper.start(0, world_log[0].gt_pose_utm, sigma_xy_m=1.0)


def test_start_from_particles_uses_them(tiny_net, world_map, world_log):
    stepper = RunStepper(world_log, world_map, _localizer(tiny_net, world_map))
    gt_local = np.array([*world_map.utm_to_local(world_log[0].gt_pose_utm[:2]), world_log[0].gt_pose_utm[2]])
    poses = torch.tensor(gt_local, dtype=torch.float32).repeat(20, 1)
    poses[10:, 0] += 40.0  # two modes, 40 m apart
    particles = ParticleSet(poses, torch.full((20,), -np.log(20.0)), world_log[0].timestamp_s)
    result = stepper.start_from_particles(0, particles)
    assert result.particles.num_particles == 20
    assert set(np.round(result.particles.poses[:, 0].numpy() - gt_local[0]).tolist()) <= {0.0, 40.0}


def test_new_filter_parameters_apply_from_the_next_step(tiny_net, world_map, world_log):
    localizer = _localizer(tiny_net, world_map, n=32)
    stepper = RunStepper(world_log, world_map, localizer)
    stepper.start(0, world_log[0].gt_pose_utm)
    mark = stepper.checkpoint()
    reference = stepper.step()

    stepper.restore(mark)
    localizer.set_filter_config(FilterConfig(num_particles=96, tau_s=0.05))
    assert localizer.pf.config.tau_s == 0.05
    assert localizer.state.particles.num_particles == 96  # resampled to the new count at once
    assert torch.allclose(localizer.state.particles.weights.sum(), torch.tensor(1.0))
    changed = stepper.step()
    assert changed.particles.num_particles == 96 and reference.particles.num_particles == 32
    # A sharper likelihood (τ_s 1 → 0.05) concentrates the weights: the ESS share drops.
    assert changed.ess / 96 < reference.ess / 32
