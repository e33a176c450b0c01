"""Lost-track detection and recovery: the monitor on healthy, kidnapped and flat likelihoods, particle
mixing, and `RecoveringLocalizer` with the learned model on a generated world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.config.schema import FilterConfig
from bevpf_core.filter.particle_filter import ParticleFilter
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geometry import se2
from bevpf_core.localization.global_init import MapFeatureCache, encode_map_features
from bevpf_core.localization.localizer import (
    ParticleFilterLocalizer,
    odometry_increment,
)
from bevpf_core.localization.observation import LearnedObservationModel
from bevpf_core.localization.recovery import (
    FrameHealth,
    LostTrackMonitor,
    MonitorState,
    RecoveringLocalizer,
    RecoveryConfig,
    ScoreTap,
    frame_health,
    mix_particles,
    update_monitor,
)

# ---------------------------------------------------------------------------------------- the monitor


class PeakScores:
    """An observation model whose raw score peaks at a 'true' pose (the observation): 0.4 at the truth,
    falling off over ~2 m and 0.2 rad like the learned model's; `flat` scores every pose the same."""

    def __init__(self, noise: float, generator: torch.Generator) -> None:
        self.noise, self.generator = noise, generator

    def uncertainty(self, observation) -> None:
        return None

    def log_likelihood(self, poses, observation):
        truth, flat = observation
        if flat:
            return torch.zeros(poses.shape[0])
        d2 = ((poses[:, :2] - truth[:2]) ** 2).sum(1) / 2.0**2 + se2.wrap_angle(poses[:, 2] - truth[2]) ** 2 / 0.2**2
        return 0.4 * torch.exp(-0.5 * d2) + self.noise * torch.randn(poses.shape[0], generator=self.generator)


def drive(kind: str, frames: int = 80, event_at: int = 40, seed: int = 0):
    """Run a filter on PeakScores for `frames` frames; at `event_at` the truth jumps 50 m ("kidnap") or
    the likelihood goes flat ("flat"); "healthy" has neither. Returns the monitor's decisions."""
    g = torch.Generator().manual_seed(seed)
    tap = ScoreTap(PeakScores(0.01, g))  # keeps each step's raw scores
    pf = ParticleFilter(FilterConfig(tau_s=0.05, num_particles=200), observation_model=tap)
    truth = torch.tensor([0.0, 0.0, 0.3])
    state = pf.init(truth, g)
    monitor = LostTrackMonitor(RecoveryConfig())
    u = torch.tensor([1.0, 0.0, 0.02])
    decisions = []
    for t in range(frames):
        truth = se2.compose(truth, u)
        if kind == "kidnap" and t == event_at:
            truth = truth + torch.tensor([30.0, 40.0, 0.0])
        flat = kind == "flat" and t >= event_at
        state, info = pf.step(state, u, (truth, flat), g)
        decisions.append(monitor.update(frame_health(tap.last_scores, info)))
    return decisions, monitor


def test_monitor_stays_quiet_on_a_healthy_run():
    for seed in range(3):
        decisions, monitor = drive("healthy", frames=150, seed=seed)
        assert not any(d.lost for d in decisions)
        assert not any(d.suspicious for d in decisions)
        assert monitor.state.baseline_mean == pytest.approx(0.4, abs=0.05)


@pytest.mark.parametrize("kind", ["kidnap", "flat"])
def test_monitor_declares_lost_when_the_likelihood_collapses_or_goes_flat(kind):
    config = RecoveryConfig()
    decisions, _ = drive(kind, frames=60, event_at=40)
    assert not any(d.lost for d in decisions[:40])
    lost = [t for t, d in enumerate(decisions) if d.lost]
    assert lost[0] == 40 + config.patience_frames - 1  # every frame from the event on is suspicious
    assert "best score" in decisions[lost[0]].reason and decisions[lost[0]].score_drop_z > 10
    # Still lost: declared again once the cool-down is over and `patience_frames` more frames were suspicious.
    assert lost[1] == lost[0] + config.cooldown_frames + config.patience_frames


def health(score: float, ess_frac: float = 0.5, spread_m: float = 0.5, updated: bool = True) -> FrameHealth:
    return FrameHealth(score_max=score, score_mean=score / 2, ess_frac=ess_frac, spread_m=spread_m, updated=updated)


def test_monitor_is_a_pure_function_of_its_state():
    config = RecoveryConfig(warmup_frames=3, patience_frames=2, cooldown_frames=1)
    state = MonitorState()
    for x in (0.40, 0.42, 0.38):  # warm-up: statistics only
        state, decision = update_monitor(config, state, health(x))
        assert not decision.suspicious and math.isnan(decision.score_drop_z)
    assert state.frames == 3 and state.baseline_mean == pytest.approx(0.40)
    before = state
    again, _ = update_monitor(config, before, health(0.1))
    same, _ = update_monitor(config, before, health(0.1))
    assert again == same and before.suspicious_run == 0  # states are values; nothing is mutated
    # A frame without an update changes nothing.
    assert update_monitor(config, before, health(0.0, updated=False))[0] is before
    # Spread and ESS rules, with a healthy score.
    _, decision = update_monitor(config, before, health(0.4, spread_m=25.0))
    assert decision.suspicious and "spread 25.0 m" in decision.reason
    config_ess = config.model_copy(update={"min_ess_frac": 0.05})
    _, decision = update_monitor(config_ess, before, health(0.4, ess_frac=0.01))
    assert decision.suspicious and "ESS" in decision.reason
    # Two suspicious frames → lost; the next one is in the cool-down (not counted), then two more → lost.
    states, decisions = [before], []
    for _ in range(5):
        state, decision = update_monitor(config, states[-1], health(0.1))
        states.append(state)
        decisions.append(decision)
    s1, s2, s3 = states[1:4]
    assert [d.lost for d in decisions] == [False, True, False, False, True]
    assert all(d.suspicious for d in decisions)
    assert (s2.cooldown_left, s3.cooldown_left, s3.suspicious_run) == (1, 0, 0)
    # Healthy frames keep the statistics moving; suspicious ones do not.
    assert s3.baseline_mean == before.baseline_mean
    s4, _ = update_monitor(config, before, health(0.44))
    assert s4.baseline_mean == pytest.approx(0.40 + config.baseline_rate * 0.04)


def test_mix_particles_keeps_n_and_draws_the_kept_ones_by_weight():
    poses = torch.arange(30, dtype=torch.float32).reshape(10, 3)
    log_weights = torch.full((10,), -1e9)
    log_weights[7] = 0.0  # all the weight on particle 7
    particles = ParticleSet(poses, log_weights - torch.logsumexp(log_weights, 0), timestamp_s=3.0)
    injected = ParticleSet(torch.full((4, 3), -1.0), torch.full((4,), -math.log(4)))
    mixed = mix_particles(particles, injected, torch.Generator().manual_seed(0))
    assert mixed.num_particles == 10 and mixed.timestamp_s == 3.0
    assert torch.equal(mixed.poses[:6], poses[7].expand(6, 3))
    assert torch.equal(mixed.poses[6:], injected.poses)
    torch.testing.assert_close(mixed.log_weights, torch.full((10,), -math.log(10)))
    with pytest.raises(ValueError, match="cannot inject 11 particles into a set of 10"):
        mix_particles(particles, ParticleSet(torch.zeros(11, 3), torch.full((11,), -math.log(11))),
                      torch.Generator())


# ---------------------------------------------------------------------------------------- the localizer


@pytest.fixture(scope="module")
def world_features(tiny_net, world_map):
    threads = torch.get_num_threads()  # module fixtures run before the autouse one-thread fixture
    torch.set_num_threads(1)
    try:
        return encode_map_features(tiny_net, world_map)
    finally:
        torch.set_num_threads(threads)


def recovering(tiny_net, world_map, features, config: RecoveryConfig, seed: int = 0):
    tap = ScoreTap(LearnedObservationModel(tiny_net, world_map, cache=MapFeatureCache(features, world_map)))
    pf = ParticleFilter(FilterConfig(num_particles=64, tau_s=0.05), observation_model=tap)
    return RecoveringLocalizer(pf, tap, torch.Generator().manual_seed(seed), config, net=tiny_net,
                               map_features=features)


def run_frames(localizer, world_log, world_map, frames: int):
    gt = world_log[0].gt_pose_utm
    estimates = [localizer.start(world_log[0], np.array([*world_map.utm_to_local(gt[:2]), gt[2]]))]
    for i in range(1, frames):
        u = odometry_increment(world_log[i - 1].odom_pose, world_log[i].odom_pose)
        estimates.append(localizer.step(world_log[i], u))
    return estimates


# Every frame after the warm-up is "suspicious" (no cloud is tighter than 1 µm): lost at the 4th frame.
ALWAYS = dict(warmup_frames=2, patience_frames=2, cooldown_frames=100, max_spread_m=1e-6)


@pytest.mark.parametrize("action", ["global", "spread", "none"])
def test_recovering_localizer_reinjects_particles_when_lost(tiny_net, world_map, world_log, world_features, action):
    config = RecoveryConfig(action=action, reinject_frac=0.5, **ALWAYS)
    localizer = recovering(tiny_net, world_map, world_features, config)
    run_frames(localizer, world_log, world_map, 3)
    estimate = localizer.step(world_log[3], odometry_increment(world_log[2].odom_pose, world_log[3].odom_pose))
    assert localizer.last_decision.lost and "spread" in localizer.last_decision.reason
    [event] = localizer.events
    assert event.frame_index == 3 and event.timestamp_s == world_log[3].timestamp_s
    assert event.action == action and event.to_dict()["action"] == action
    np.testing.assert_array_equal(event.estimate_local, estimate.pose_local)
    stepped = estimate.particles  # the filter's particles of this frame
    after = localizer.state.particles
    if action == "none":
        assert event.num_injected == 0 and after is stepped
        return
    assert event.num_injected == 32 and after.num_particles == 64
    torch.testing.assert_close(after.log_weights, torch.full((64,), -math.log(64)))
    kept, new = after.poses[:32], after.poses[32:].double()
    assert bool((kept[:, None] == stepped.poses[None]).all(dim=2).any(dim=1).all())  # drawn from the cloud
    if action == "spread":
        assert event.best_mode_local is None and event.best_mode_score is None
        std = float(new[:, :2].std(0).mean())  # 32 draws of N(estimate, 30 m): within ±40 %
        assert 18.0 < std < 42.0
    else:
        assert event.best_mode_local is not None and event.search_s > 0
        # 4 of the 32 (8 modes) at least are the best mode's, within 5σ = 7.5 m of it.
        near_best = (new[:, :2] - torch.as_tensor(event.best_mode_local[:2])).norm(dim=1) < 7.5
        assert int(near_best.sum()) >= 4


def test_recovering_localizer_state_steps_back(tiny_net, world_map, world_log, world_features):
    localizer = recovering(tiny_net, world_map, world_features, RecoveryConfig(action="spread", **ALWAYS))
    run_frames(localizer, world_log, world_map, 2)
    saved = localizer.save_state()

    def steps():
        return [localizer.step(world_log[i], odometry_increment(world_log[i - 1].odom_pose, world_log[i].odom_pose))
                for i in range(2, 6)]

    first = steps()
    assert len(localizer.events) == 1 and localizer.monitor.state != saved.monitor  # lost (and spread) at frame 3
    localizer.restore_state(saved)
    assert localizer.events == [] and localizer.monitor.state == saved.monitor
    again = steps()  # the same frames again: the same particles, re-injection included
    for a, b in zip(first, again):
        assert torch.equal(a.particles.poses, b.particles.poses)
    assert len(localizer.events) == 1


def test_score_tap_passes_everything_through(tiny_net, world_map, world_log):
    inner = LearnedObservationModel(tiny_net, world_map)
    tap = ScoreTap(inner)
    gt = world_log[0].gt_pose_utm
    poses = torch.tensor([[*world_map.utm_to_local(gt[:2]), gt[2]]], dtype=torch.float32).repeat(5, 1)
    poses[:, 0] += torch.arange(5.0)
    observation = tap.observe(world_log[0])
    assert tap.last_scores is None
    scores = tap.log_likelihood(poses, observation)
    torch.testing.assert_close(tap.last_scores, inner.log_likelihood(poses, observation))
    assert torch.equal(scores, tap.last_scores)
    assert tap.uncertainty(observation) == inner.uncertainty(observation)
    assert tap.last is inner.last and tap.last is not None
    tap.last = None
    assert inner.last is None


def test_recovering_localizer_rejects_a_wrong_setup(tiny_net, world_map, world_features):
    model = LearnedObservationModel(tiny_net, world_map)
    pf = ParticleFilter(FilterConfig(), observation_model=model)
    with pytest.raises(ValueError, match="needs a ScoreTap"):
        RecoveringLocalizer(pf, model, torch.Generator(), RecoveryConfig(action="spread"))
    tap = ScoreTap(model)
    with pytest.raises(ValueError, match="pf.observation_model must be the given model"):
        RecoveringLocalizer(pf, tap, torch.Generator(), RecoveryConfig(action="spread"))
    pf = ParticleFilter(FilterConfig(), observation_model=tap)
    with pytest.raises(ValueError, match="needs net and map_features"):
        RecoveringLocalizer(pf, tap, torch.Generator(), RecoveryConfig())
    localizer = RecoveringLocalizer(pf, tap, torch.Generator(), RecoveryConfig(action="spread"))
    assert isinstance(localizer, ParticleFilterLocalizer) and localizer.tap is tap  # RunStepper drives it
    config = RecoveryConfig(action="spread")
    with pytest.raises(ValueError, match="action"):  # validated on assignment: a typo fails
        config.action = "teleport"
