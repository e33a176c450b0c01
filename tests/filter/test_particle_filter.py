"""ParticleFilter.step: the update rule with α and τ_s, the ESS trigger, jitter, degenerate
likelihoods, reproducibility from the generator, and devices."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor

from bevpf_core.config import FilterConfig
from bevpf_core.filter import FilterState, ObservationModel, ParticleFilter, ParticleSet, apply_log_likelihood
from bevpf_core.geometry import se2

F64 = torch.float64


@dataclass(frozen=True)
class PositionFix:
    """A noisy position measurement with a frame uncertainty, for `PositionFixModel`."""

    xy: Tensor
    sigma2: float | None = None


class PositionFixModel:
    """Gaussian log-likelihood of a position fix (a real observation model, small enough for tests)."""

    def __init__(self, std_m: float) -> None:
        self.std_m = std_m

    def log_likelihood(self, poses: Tensor, observation: PositionFix) -> Tensor:
        d2 = ((poses[:, :2] - observation.xy.to(poses)) ** 2).sum(dim=1)
        return -0.5 * d2 / self.std_m**2 - math.log(2 * math.pi * self.std_m**2)

    def uncertainty(self, observation: PositionFix) -> float | None:
        return observation.sigma2


class GivenScores:
    """Returns prescribed scores: to feed the filter NaN, ±inf and exact values."""

    def __init__(self, scores: Tensor, sigma2: float | None = None) -> None:
        self.scores, self.sigma2 = scores, sigma2

    def log_likelihood(self, poses: Tensor, observation: object) -> Tensor:
        return self.scores.to(poses)

    def uncertainty(self, observation: object) -> float | None:
        return self.sigma2


def spread_state(pf: ParticleFilter, seed: int = 0) -> FilterState:
    return pf.init([0.0, 0.0, 0.0], torch.Generator().manual_seed(seed), sigma=[2.0, 2.0, 0.3])


def test_models_satisfy_the_protocol():
    assert isinstance(PositionFixModel(1.0), ObservationModel)
    assert isinstance(GivenScores(torch.zeros(3)), ObservationModel)


@pytest.mark.parametrize("use_uncertainty", [True, False])
def test_update_is_alpha_scaled_score_over_tau_with_ema(use_uncertainty):
    n = 8
    scores = torch.linspace(-3.0, 1.0, n, dtype=F64)
    cfg = FilterConfig(num_particles=n, tau_s=0.5, tau_alpha=0.3, gamma=2.0, sigma_ema_rate=0.2, sigma_ema_init=1.0,
                       use_uncertainty=use_uncertainty, ess_threshold_frac=0.0)
    pf = ParticleFilter(cfg, observation_model=GivenScores(scores, sigma2=0.5), dtype=F64)
    state = spread_state(pf)
    new, info = pf.step(state, None, object(), torch.Generator().manual_seed(1))
    ema = 1.0 + 0.2 * (0.5 - 1.0)
    alpha = 1.0 / (1.0 + (ema / 0.3) ** 2.0) if use_uncertainty else 1.0
    expected = torch.log_softmax(state.particles.log_weights + alpha * scores / 0.5, dim=0)
    torch.testing.assert_close(new.particles.log_weights, expected)
    assert info.alpha == pytest.approx(alpha) and info.sigma2 == 0.5
    assert info.sigma2_ema == pytest.approx(ema) and new.sigma2_ema == pytest.approx(ema)
    assert info.updated and not info.predicted and not info.resampled and not info.degenerate
    assert info.ess == pytest.approx(new.particles.ess)
    # The EMA goes on from there at the next frame.
    _, info2 = pf.step(new, None, object(), torch.Generator().manual_seed(2))
    assert info2.sigma2_ema == pytest.approx(ema + 0.2 * (0.5 - ema))


def test_no_uncertainty_means_no_attenuation_and_no_ema_change():
    scores = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64)
    pf = ParticleFilter(FilterConfig(num_particles=4, ess_threshold_frac=0.0), observation_model=GivenScores(scores),
                        dtype=F64)
    state = spread_state(pf)
    new, info = pf.step(state, None, object(), torch.Generator())
    assert info.alpha == 1.0 and info.sigma2 is None and new.sigma2_ema == state.sigma2_ema
    torch.testing.assert_close(new.particles.weights, torch.softmax(scores, 0))


def test_predict_only_keeps_weights_and_needs_no_model():
    pf = ParticleFilter(FilterConfig(num_particles=32))
    state = spread_state(pf)
    new, info = pf.step(state, [1.0, 0.0, 0.1], None, torch.Generator().manual_seed(0), timestamp_s=4.0)
    assert torch.equal(new.particles.log_weights, state.particles.log_weights)
    assert info.predicted and not info.updated and info.alpha is None
    assert new.particles.timestamp_s == 4.0 and new.step_count == 1 and info.step == 1
    assert new.recent_motions.shape == (1, 3)
    # No odometry and no observation: nothing moves.
    same, _ = pf.step(state, None, None, torch.Generator())
    assert torch.equal(same.particles.poses, state.particles.poses)


def test_step_does_not_modify_its_input_state():
    pf = ParticleFilter(FilterConfig(num_particles=64, ess_threshold_frac=1.0),
                        observation_model=PositionFixModel(0.5))
    state = spread_state(pf)
    poses, log_w = state.particles.poses.clone(), state.particles.log_weights.clone()
    pf.step(state, [1.0, 0.0, 0.0], PositionFix(torch.tensor([1.0, 0.0])), torch.Generator().manual_seed(0))
    assert torch.equal(state.particles.poses, poses) and torch.equal(state.particles.log_weights, log_w)


def test_resamples_iff_ess_below_threshold():
    n = 100
    log_w = torch.log_softmax(torch.linspace(0.0, 3.0, n, dtype=F64), 0)
    particles = ParticleSet(torch.randn(n, 3, dtype=F64, generator=torch.Generator().manual_seed(0)), log_w)
    ess = particles.ess
    for frac, should in [(ess / n + 1e-3, True), (ess / n - 1e-3, False), (0.0, False)]:
        cfg = FilterConfig(num_particles=n, ess_threshold_frac=frac, resample_jitter=(0, 0, 0))
        pf = ParticleFilter(cfg, dtype=F64)
        state = pf.state_from_particles(particles)
        new, info = pf.step(state, None, None, torch.Generator().manual_seed(1))
        assert info.resampled is should and info.ess == pytest.approx(ess)
        assert info.ess_threshold == pytest.approx(frac * n)
        if should:
            torch.testing.assert_close(new.particles.weights, torch.full((n,), 1.0 / n, dtype=F64))
            # Without jitter, every new particle is a copy of an old one.
            matches = (new.particles.poses[:, None] == particles.poses[None]).all(-1).any(-1)
            assert bool(matches.all())
            # The posterior estimate is reported before resampling.
            torch.testing.assert_close(info.estimate, particles.estimate())
        else:
            assert torch.equal(new.particles.poses, particles.poses)


def test_jitter_after_resampling():
    n = 20_000
    jitter = (0.1, 0.2, 0.05)
    pf = ParticleFilter(FilterConfig(num_particles=n, ess_threshold_frac=1.0, resample_jitter=jitter), dtype=F64)
    base = torch.tensor([1.0, 2.0, -3.1], dtype=F64)
    # All mass on one particle: resampling makes n copies of it, the jitter spreads them.
    log_w = torch.full((n,), -math.inf, dtype=F64)
    log_w[0] = 0.0
    poses = base.expand(n, 3).clone()
    poses[1:] += 50.0
    state = pf.state_from_particles(ParticleSet(poses, log_w))
    new, info = pf.step(state, None, None, torch.Generator().manual_seed(3))
    assert info.resampled
    delta = se2.log(se2.relative(base, new.particles.poses))
    sigma = torch.tensor(jitter, dtype=F64)
    assert bool(((delta.std(0) - sigma).abs() < 5 * sigma / math.sqrt(2 * n)).all()), delta.std(0)
    assert bool((delta.mean(0).abs() < 5 * sigma / math.sqrt(n)).all())


def test_nan_scores_count_as_minus_inf():
    scores = torch.tensor([0.0, float("nan"), 1.0, float("inf"), -float("inf"), 2.0], dtype=F64)
    pf = ParticleFilter(FilterConfig(num_particles=6, ess_threshold_frac=0.0), observation_model=GivenScores(scores),
                        dtype=F64)
    state = spread_state(pf)
    new, info = pf.step(state, None, object(), torch.Generator())
    assert info.updated and info.degenerate and info.num_invalid == 2 and "NaN" in info.reason
    w = new.particles.weights
    assert w[1] == 0 and w[3] == 0 and w[4] == 0
    valid = torch.tensor([0.0, 1.0, 2.0], dtype=F64)
    torch.testing.assert_close(w[[0, 2, 5]], torch.softmax(valid, 0))
    assert bool(torch.isfinite(info.estimate).all())


@pytest.mark.parametrize("bad", [float("nan"), -float("inf")])
def test_all_invalid_scores_keep_the_previous_weights_and_recover(bad):
    n = 16
    model = GivenScores(torch.full((n,), bad, dtype=F64), sigma2=0.1)
    pf = ParticleFilter(FilterConfig(num_particles=n, ess_threshold_frac=0.0), observation_model=model, dtype=F64)
    state = spread_state(pf)
    new, info = pf.step(state, [1.0, 0.0, 0.0], object(), torch.Generator().manual_seed(0))
    assert info.degenerate and not info.updated and info.alpha is None
    assert "observation ignored" in info.reason
    assert torch.equal(new.particles.log_weights, state.particles.log_weights)
    assert new.sigma2_ema == state.sigma2_ema  # an ignored observation does not move the EMA
    assert bool(torch.isfinite(info.estimate).all()) and bool(torch.isfinite(info.covariance).all())
    # The next valid observation is applied normally.
    model.scores = torch.linspace(0.0, 1.0, n, dtype=F64)
    _, info2 = pf.step(new, None, object(), torch.Generator())
    assert info2.updated and not info2.degenerate and info2.reason == ""


def test_non_finite_frame_uncertainty_ignores_the_observation():
    pf = ParticleFilter(FilterConfig(num_particles=4), observation_model=GivenScores(torch.zeros(4), float("nan")))
    state = spread_state(pf)
    new, info = pf.step(state, None, object(), torch.Generator())
    assert info.degenerate and not info.updated and "sigma2" in info.reason
    assert new.sigma2_ema == state.sigma2_ema


def test_apply_log_likelihood_rejects_total_zero_likelihood():
    log_w = torch.log(torch.tensor([0.5, 0.5, 0.0], dtype=F64))
    scores = torch.tensor([-math.inf, -math.inf, 3.0], dtype=F64)  # only the zero-weight particle fits
    result = apply_log_likelihood(log_w, scores, 1.0)
    assert not result.applied and torch.equal(result.log_weights, log_w) and result.num_invalid == 0


def test_bad_inputs_raise_clear_errors():
    pf = ParticleFilter(FilterConfig(num_particles=4))
    state = spread_state(pf)
    g = torch.Generator()
    with pytest.raises(ValueError, match="no observation_model"):
        pf.step(state, None, object(), g)
    with pytest.raises(ValueError, match="finite"):
        pf.step(state, [float("nan"), 0.0, 0.0], None, g)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        pf.step(state, [1.0, 0.0], None, g)
    bad_model = ParticleFilter(FilterConfig(num_particles=4), observation_model=GivenScores(torch.zeros(5)))
    with pytest.raises(ValueError, match=r"GivenScores.log_likelihood returned shape \(5,\), expected \(4,\)"):
        bad_model.step(state, None, object(), g)


def _run(pf: ParticleFilter, state: FilterState, g: torch.Generator, steps: range) -> tuple[list[FilterState], list]:
    states, infos = [], []
    for t in steps:
        u = [1.0, 0.05 * math.sin(t), 0.1 * math.cos(t)]
        fix = PositionFix(torch.tensor([float(t), 0.0]), sigma2=0.2 + 0.1 * (t % 3))
        state, info = pf.step(state, u, fix, g, timestamp_s=float(t))
        states.append(state)
        infos.append(info)
    return states, infos


def test_restoring_state_and_generator_reproduces_the_run_exactly():
    cfg = FilterConfig(num_particles=128, motion_noise="authors")
    pf = ParticleFilter(cfg, observation_model=PositionFixModel(1.0))
    g = torch.Generator().manual_seed(42)
    state0 = pf.init([0.0, 0.0, 0.0], g)
    first, _ = _run(pf, state0, g, range(10))
    checkpoint, generator_state = first[-1], g.get_state()
    rest, infos = _run(pf, checkpoint, g, range(10, 20))
    # Resampling and jitter (which draw from the generator too) happen in the replayed part.
    assert any(info.resampled for info in infos)
    # Step back to step 10 and replay: identical to the bit.
    g.set_state(generator_state)
    replay, _ = _run(pf, checkpoint, g, range(10, 20))
    for a, b in zip(rest, replay, strict=True):
        assert torch.equal(a.particles.poses, b.particles.poses)
        assert torch.equal(a.particles.log_weights, b.particles.log_weights)
        assert a.sigma2_ema == b.sigma2_ema and torch.equal(a.recent_motions, b.recent_motions)
    # A fresh run from the same seed gives the same trajectory too.
    g2 = torch.Generator().manual_seed(42)
    again, _ = _run(pf, pf.init([0.0, 0.0, 0.0], g2), g2, range(20))
    assert torch.equal(again[-1].particles.poses, rest[-1].particles.poses)


def test_step_on_device(device):
    pf = ParticleFilter(FilterConfig(num_particles=256, ess_threshold_frac=1.0), device,
                        observation_model=PositionFixModel(0.5))
    g = torch.Generator().manual_seed(0)  # a CPU generator drives any device
    state = pf.init([0.0, 0.0, 0.0], g)
    assert state.particles.poses.device.type == device.type
    for t in range(1, 6):
        state, info = pf.step(state, [1.0, 0.0, 0.0], PositionFix(torch.tensor([float(t), 0.0], device=device)), g)
    assert state.particles.poses.device.type == device.type
    assert state.particles.log_weights.device.type == device.type
    assert info.estimate.device.type == "cpu" and info.estimate.dtype == F64
    assert info.resampled and bool(torch.isfinite(info.estimate).all())
    assert abs(float(info.estimate[0]) - 5.0) < 0.5 and abs(float(info.estimate[1])) < 0.5
    if device.type != "cpu":
        with pytest.raises(ValueError, match="state.to"):
            ParticleFilter(FilterConfig(num_particles=256)).step(state, None, None, g)
