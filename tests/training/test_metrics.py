"""Retrieval metrics on hand-made scores equal hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevpf_core.training.metrics import RetrievalMetrics, auroc, candidate_ranks, recall_at_k, z_separation

# Positive first. Ranks: 1, 3 (two negatives above), 2 (a tie counts against), 6 (last of 6).
SCORES = np.array(
    [
        [0.9, 0.1, 0.2, 0.3, 0.0, -0.1],
        [0.5, 0.6, 0.7, 0.1, 0.2, 0.3],
        [0.4, 0.4, 0.1, 0.0, 0.2, 0.3],
        [0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
    ]
)


def test_ranks_count_ties_against_the_positive():
    assert candidate_ranks(SCORES).tolist() == [1, 3, 2, 6]
    assert candidate_ranks(np.zeros((1, 64))).tolist() == [64]  # a constant score ranks last


def test_recall_at_k_hand_values():
    ranks = candidate_ranks(SCORES)
    assert recall_at_k(ranks, 1) == 0.25
    assert recall_at_k(ranks, 2) == 0.5
    assert recall_at_k(ranks, 5) == 0.75
    assert recall_at_k(ranks, 10) == 1.0


def test_z_separation_hand_value():
    neg = SCORES[0, 1:]
    mean = neg.mean()  # 0.1
    std = math.sqrt(((neg - mean) ** 2).mean())  # population std
    assert z_separation(SCORES)[0] == pytest.approx((0.9 - mean) / std, rel=1e-12)
    assert z_separation(np.array([[1.0, 0.0, 0.0]]))[0] == pytest.approx(1e6)  # std floored at 1e-6


def test_auroc_hand_values():
    # Positives score 0.35 and 0.8, negatives 0.1 and 0.4: 3 of 4 pairs ordered → 0.75.
    assert auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == pytest.approx(0.75)
    assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], [1, 1, 0, 0]) == 0.0
    assert auroc([0.5, 0.5, 0.5], [0, 1, 1]) == 0.5  # ties count one half
    # One tie between a positive and a negative out of 2·2 pairs: (3 + 0.5) / 4.
    assert auroc([0.1, 0.5, 0.5, 0.9], [0, 0, 1, 1]) == pytest.approx(0.875)
    assert math.isnan(auroc([0.1, 0.2], [1, 1]))
    with pytest.raises(ValueError):
        auroc([0.1, 0.2], [1])


def test_auroc_matches_the_pairwise_definition_on_random_data():
    rng = np.random.default_rng(0)
    s = rng.integers(0, 5, 60).astype(float)  # many ties
    y = rng.random(60) < 0.4
    pos, neg = s[y], s[~y]
    pairwise = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert auroc(s, y) == pytest.approx(pairwise, rel=1e-12)


def test_retrieval_metrics_accumulate_batches():
    m = RetrievalMetrics()
    assert m.compute() == {"count": 0}
    log_sigma2 = np.array([-1.0, 0.5, 0.0, 2.0])  # the failures (rows 1-3) are the more uncertain ones
    m.update(SCORES[:2], log_sigma2[:2])
    m.update(SCORES[2:], log_sigma2[2:])
    out = m.compute()
    assert out["count"] == 4
    assert out["recall@1"] == 0.25 and out["recall@5"] == 0.75 and out["recall@10"] == 1.0
    assert out["mrr"] == pytest.approx((1 + 1 / 3 + 1 / 2 + 1 / 6) / 4)
    assert out["mean_rank"] == 3.0
    assert out["auroc_sigma_fail"] == 1.0  # the success has the lowest σ
    assert out["z_sep"] == pytest.approx(z_separation(SCORES).mean())
    with pytest.raises(ValueError, match="uncertainties"):
        m.update(SCORES, log_sigma2[:2])
