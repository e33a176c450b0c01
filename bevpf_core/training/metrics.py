"""Retrieval metrics of the candidate scores: Recall@k, MRR, z-separation, and the AUROC of σ for top-1 failures.

Each sample has 1 + N candidate scores with the positive in column 0 (the in-crop candidates only;
cross-batch negatives are a training device and not counted here). The positive's rank is
`1 + #(negatives scoring ≥ the positive)` — ties count against it, so a constant score ranks last.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RetrievalMetrics", "auroc", "candidate_ranks", "recall_at_k", "z_separation"]


def _as_scores(scores) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 2:
        raise ValueError(f"scores must be (B, 1 + N) with N ≥ 1, got shape {s.shape}")
    return s


def candidate_ranks(scores) -> np.ndarray:
    """(B,) int64 rank of the positive (column 0) among its candidates (B, 1 + N); 1 is best."""
    s = _as_scores(scores)
    return 1 + (s[:, 1:] >= s[:, :1]).sum(axis=1)


def recall_at_k(ranks, k: int) -> float:
    """Share of samples whose positive ranks within the top k."""
    ranks = np.asarray(ranks)
    return float((ranks <= k).mean()) if ranks.size else math.nan


def z_separation(scores) -> np.ndarray:
    """(B,) `(s⁺ − mean(s⁻)) / std(s⁻)` per sample (population std, floored at 1e-6)."""
    s = _as_scores(scores)
    neg = s[:, 1:]
    return (s[:, 0] - neg.mean(axis=1)) / np.maximum(neg.std(axis=1), 1e-6)


def auroc(scores, labels) -> float:
    """Area under the ROC curve of `scores` separating `labels` (True = positive class).

    The Mann–Whitney form: the probability that a random positive scores above a random negative,
    ties counting one half. NaN when either class is empty.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in size")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), dtype=np.float64)
    sorted_s = s[order]
    # Average ranks (1-based) over ties.
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


class RetrievalMetrics:
    """Accumulates candidate scores and frame uncertainties; `compute()` summarises them.

    Args:
        ks: the k of Recall@k.
    """

    def __init__(self, ks: tuple[int, ...] = (1, 5, 10)) -> None:
        self.ks = tuple(ks)
        self.reset()

    def reset(self) -> None:
        self._scores: list[np.ndarray] = []
        self._log_sigma2: list[np.ndarray] = []

    def update(self, scores, log_sigma2) -> None:
        """Add a batch: `scores` (B, 1 + N), positive first; `log_sigma2` (B,) the frames' log σ²."""
        s = _as_scores(scores)
        u = np.asarray(log_sigma2, dtype=np.float64).reshape(-1)
        if u.shape[0] != s.shape[0]:
            raise ValueError(f"{s.shape[0]} score rows but {u.shape[0]} uncertainties")
        self._scores.append(s)
        self._log_sigma2.append(u)

    def __len__(self) -> int:
        return sum(len(s) for s in self._scores)

    def compute(self) -> dict[str, float]:
        """The metrics over everything added.

        Returns:
            `recall@k` for each k, `mrr`, `mean_rank`, `z_sep` (mean z-separation), `pos_score`,
            `neg_score` (means), `auroc_sigma_fail` (AUROC of σ predicting a top-1 failure; NaN when
            all or none failed), `log_sigma2` (mean) and `count`. Empty: `{"count": 0}`.
        """
        if not self._scores:
            return {"count": 0}
        s = np.concatenate(self._scores)
        u = np.concatenate(self._log_sigma2)
        ranks = candidate_ranks(s)
        out = {f"recall@{k}": recall_at_k(ranks, k) for k in self.ks}
        out.update(
            mrr=float((1.0 / ranks).mean()),
            mean_rank=float(ranks.mean()),
            z_sep=float(z_separation(s).mean()),
            pos_score=float(s[:, 0].mean()),
            neg_score=float(s[:, 1:].mean()),
            auroc_sigma_fail=auroc(u, ranks > 1),
            log_sigma2=float(u.mean()),
            count=int(len(s)),
        )
        return out
