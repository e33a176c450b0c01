"""The objective: InfoNCE, uncertainty weighting, the distinctiveness target and BCE, the temperature,
cross-batch scoring consistent with `net.score`, and where gradients flow."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from bevpf_core.config.training import LossConfig
from bevpf_core.networks.model import BevOutput, build_model
from bevpf_core.networks.patch_sampler import feature_transform, sample_patches
from bevpf_core.training.losses import (
    BevPatchCriterion,
    LearnableTemperature,
    cell_cosine,
    distinctiveness_loss,
    distinctiveness_target,
    info_nce,
    pairwise_patch_scores,
    uncertainty_weighted,
)


def test_info_nce_equals_the_hand_computed_value():
    scores = torch.tensor([[0.5, 0.1, -0.2]])
    scale = 10.0
    expected = -(5.0 - math.log(math.exp(5.0) + math.exp(1.0) + math.exp(-2.0)))
    assert info_nce(scores, scale).item() == pytest.approx(expected, rel=1e-6)


def test_info_nce_is_smallest_when_the_positive_scores_highest():
    values = [0.9, 0.3, 0.1, -0.4]
    losses = {}
    for perm in itertools.permutations(values):
        losses[perm] = info_nce(torch.tensor([perm]), 20.0).item()
    best = min(losses, key=losses.get)
    assert best[0] == max(values)
    # And it decreases monotonically as the positive's score rises past the negatives.
    rising = [info_nce(torch.tensor([[s, 0.2, 0.1]]), 20.0).item() for s in (-0.5, 0.0, 0.2, 0.5, 1.0)]
    assert all(a > b for a, b in zip(rising, rising[1:]))
    assert rising[-1] == pytest.approx(math.log1p(math.exp(-16.0) + math.exp(-18.0)), abs=1e-6)  # float32


def test_info_nce_mask_drops_candidates():
    scores = torch.tensor([[0.5, 0.1, 0.4, -0.2]])
    valid = torch.tensor([[True, True, False, True]])
    assert info_nce(scores, 10.0, valid).item() == pytest.approx(info_nce(scores[:, [0, 1, 3]], 10.0).item(), rel=1e-6)
    with pytest.raises(ValueError, match="positive"):
        info_nce(scores, 10.0, torch.tensor([[False, True, True, True]]))


def test_uncertainty_weighting_is_nce_over_sigma2_plus_log_sigma2():
    nce = torch.tensor([2.0, 0.5])
    u = torch.tensor([math.log(2.0), 0.0])
    expected = ((2.0 / 2.0 + math.log(2.0)) + (0.5 / 1.0 + 0.0)) / 2
    assert uncertainty_weighted(nce, u).item() == pytest.approx(expected, rel=1e-6)
    # For a fixed NCE, the loss is minimal at σ² = NCE (d/du: −exp(−u)·NCE + 1 = 0).
    us = torch.linspace(-3, 3, 601)
    best = us[torch.stack([uncertainty_weighted(torch.tensor([2.0]), u[None]) for u in us]).argmin()]
    assert best.item() == pytest.approx(math.log(2.0), abs=0.01)


def test_distinctiveness_target_formula():
    phi_pos, phi_hard = torch.tensor([0.5, -0.2]), torch.tensor([0.2, 0.3])
    target = distinctiveness_target(phi_pos, phi_hard, 10.0, 2.0)
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    assert target[0].item() == pytest.approx(sig(5.0) * sig(0.6), rel=1e-6)
    assert target[1].item() == pytest.approx(sig(-2.0) * sig(-1.0), rel=1e-6)


def test_distinctiveness_loss_averages_over_valid_cells_only():
    logits = torch.tensor([[[[0.0, 2.0], [-1.0, 5.0]]]])
    target = torch.tensor([[[0.25, 1.0], [0.0, 0.5]]])
    valid = torch.tensor([[[[True, True], [False, False]]]])
    bce = lambda x, t: -(t * math.log(1 / (1 + math.exp(-x))) + (1 - t) * math.log(1 - 1 / (1 + math.exp(-x))))  # noqa: E731
    expected = (bce(0.0, 0.25) + bce(2.0, 1.0)) / 2
    assert distinctiveness_loss(logits, target, valid).item() == pytest.approx(expected, rel=1e-6)
    assert distinctiveness_loss(logits, target, torch.zeros_like(valid)).item() == 0.0
    # Its minimum over C is the target's entropy, reached at C = target.
    t = torch.full((1, 1, 1), 0.25)
    entropy = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    ones = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    assert distinctiveness_loss(torch.logit(t)[:, None], t, ones).item() == pytest.approx(entropy, rel=1e-5)
    assert distinctiveness_loss(torch.logit(t)[:, None] + 0.3, t, ones).item() > entropy


def test_temperature_starts_at_init_and_is_clamped_at_the_minimum():
    temp = LearnableTemperature(0.05, 0.01)
    assert temp.temperature == pytest.approx(0.05, rel=1e-6)
    assert temp.scale().item() == pytest.approx(20.0, rel=1e-6)
    with torch.no_grad():
        temp.log_scale.fill_(math.log(1 / 0.001))  # would be τ = 0.001
    assert temp.temperature == pytest.approx(0.01, rel=1e-6)
    temp.scale().backward()
    assert temp.log_scale.grad.item() == 0.0  # clamped: no gradient pushes it further
    with pytest.raises(ValueError):
        LearnableTemperature(0.005, 0.01)


def test_temperature_learns_within_the_clamp():
    temp = LearnableTemperature(0.05, 0.01)
    info_nce(torch.tensor([[0.9, 0.1, 0.0]]), temp.scale()).backward()
    assert temp.log_scale.grad.item() < 0  # a sharper softmax lowers the loss when the positive wins


def test_cell_cosine_hand_values():
    G = torch.tensor([1.0, 0.0, 2.0, 2.0]).reshape(1, 2, 1, 2)  # cell 0: (1, 2); cell 1: (0, 2)
    patches = torch.tensor([[2.0, 0.0], [4.0, 0.0]]).reshape(1, 1, 2, 1, 2)  # (2, 4), (0, 0)
    phi = cell_cosine(G, patches)
    assert phi[0, 0, 0, 0].item() == pytest.approx((2 + 8) / (math.sqrt(5) * math.sqrt(20)), rel=1e-6)
    assert phi[0, 0, 0, 1].item() == 0.0  # an all-zero (out-of-crop) patch cell


@pytest.mark.parametrize("normalization", ["valid_cells", "grid_cells"])
def test_pairwise_scores_agree_with_net_score(tiny_model, seeded, normalization):
    net = build_model(tiny_model.model_copy(update={"score_normalization": normalization})).eval()
    gen = torch.Generator().manual_seed(1)
    B, D, H = 3, tiny_model.feature_dim, tiny_model.bev_cells
    bev = BevOutput(
        G=torch.randn(B, D, H, H, generator=gen),
        C_logits=torch.randn(B, 1, H, H, generator=gen),
        valid=torch.rand(B, 1, H, H, generator=gen) > 0.4,
        log_sigma2=torch.zeros(B),
        res_m_per_px=torch.tensor([0.3, 0.2, 0.4]),
    )
    F_aerial = torch.randn(B, D, 32, 32, generator=gen)
    T_local_crop = torch.tensor([[0.3, 0.0, -19.2], [0.0, -0.3, 19.2], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    poses = torch.cat([torch.randn(B, 1, 2, generator=gen) * 3, torch.rand(B, 1, 1, generator=gen) * 6 - 3], dim=-1)
    T_feat = feature_transform(T_local_crop, 4)
    direct = net.score(bev, F_aerial, poses, T_feat)[:, 0]  # (B,)
    patches = sample_patches(F_aerial, poses, T_feat, (H, H), bev.res_m_per_px)[:, 0]
    pairwise = pairwise_patch_scores(bev.G, bev.C_logits, bev.valid, patches, normalization)
    torch.testing.assert_close(pairwise.diagonal(), direct, atol=1e-5, rtol=1e-4)


def _leaf_bev(net, B: int, gen: torch.Generator) -> BevOutput:
    c = net.config
    H = c.bev_cells
    return BevOutput(
        G=torch.randn(B, c.feature_dim, H, H, generator=gen).requires_grad_(),
        C_logits=torch.randn(B, 1, H, H, generator=gen).requires_grad_(),
        valid=torch.rand(B, 1, H, H, generator=gen) > 0.3,
        log_sigma2=torch.zeros(B).requires_grad_(),
        res_m_per_px=torch.full((B,), 0.3),
    )


@pytest.mark.parametrize("distinct_weight", [0.0, 1.0])
def test_matching_loss_passes_no_gradient_into_the_distinctiveness_map(tiny_model, seeded, distinct_weight):
    net = build_model(tiny_model)
    gen = torch.Generator().manual_seed(2)
    B, N = 2, 8
    bev = _leaf_bev(net, B, gen)
    F_aerial = torch.randn(B, tiny_model.feature_dim, 32, 32, generator=gen).requires_grad_()
    T_local_crop = torch.tensor([[0.3, 0.0, -19.2], [0.0, -0.3, 19.2], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    poses = torch.cat([torch.randn(B, N, 2, generator=gen) * 5, torch.rand(B, N, 1, generator=gen)], dim=-1)
    criterion = BevPatchCriterion(LossConfig(distinct_weight=distinct_weight))
    cross = torch.tensor([[False, True], [True, False]])
    terms = criterion(net, bev, F_aerial, poses, feature_transform(T_local_crop, 4), cross)
    terms.loss.backward()
    assert terms.cross_negatives == 2
    assert bev.G.grad.abs().sum() > 0 and F_aerial.grad.abs().sum() > 0 and bev.log_sigma2.grad.abs().sum() > 0
    c_grad = 0.0 if bev.C_logits.grad is None else bev.C_logits.grad.abs().sum().item()
    if distinct_weight == 0:
        assert c_grad == 0.0
        assert terms.distinct.item() == terms.distinct_floor.item() == 0.0
    else:
        assert c_grad > 0.0
        assert terms.distinct.item() > terms.distinct_floor.item() > 0.0
    assert terms.scores.shape == (B, N)
    assert criterion.temperature.log_scale.grad is not None
