"""The training objective of BEV-Patch-Net (paper Sec. III-D; docs/design.md §3.3).

    L = L_match + λ_d · L_distinct

- **L_match**, uncertainty-weighted InfoNCE over the candidates of each sample (1 positive + N in-crop
  negatives + the other samples' positives where far enough), at a learnable temperature τ
  (init 0.05, clamped at ≥ 0.01). With u = log σ² of the frame: `exp(−u) · NCE + u` (the authors'
  code form of `NCE / σ² + log σ²`). Gradients do not flow into the distinctiveness map C here, so
  the network cannot lower the loss by inflating C.
- **L_distinct**, BCE between sigmoid(C) and the self-supervised target
  `C* = sigmoid(c_p · φ⁺) · sigmoid(c_m · (φ⁺ − φ⁻_hard))`, with φ the per-cell cosine similarity of
  G and the aerial patch at the positive (φ⁺) and at the highest-scoring negative (φ⁻_hard); the
  target carries no gradient. The BCE is averaged over the valid BEV cells (the authors average over
  the whole grid; cells without lifted points carry no information and have zero weight in the score).

`net.score` (`bevpf_core.networks.scoring.score_poses`) gives the matching scores; this module adds
what training needs on top of it: per-cell cosine maps of sampled patches (`cell_cosine`) and scores
of each BEV against other samples' patches (`pairwise_patch_scores`), with the same normalisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevpf_core.config.training import LossConfig
from bevpf_core.networks.model import BevOutput, BevPatchNet
from bevpf_core.networks.patch_sampler import sample_patches

__all__ = [
    "BevPatchCriterion",
    "LearnableTemperature",
    "LossTerms",
    "cell_cosine",
    "distinctiveness_loss",
    "distinctiveness_target",
    "info_nce",
    "pairwise_patch_scores",
    "uncertainty_weighted",
]

_EPS = 1e-6  # as in bevpf_core.networks.scoring: an all-zero (out-of-crop) patch cell has cosine 0


class LearnableTemperature(nn.Module):
    """The InfoNCE temperature τ, learned as a log logit-scale and clamped at τ ≥ `minimum`.

    Args:
        init: initial τ.
        minimum: smallest τ (the logit scale 1/τ is clamped at 1/minimum; the clamp passes no gradient).
    """

    def __init__(self, init: float = 0.05, minimum: float = 0.01) -> None:
        super().__init__()
        if not 0 < minimum <= init:
            raise ValueError(f"need 0 < minimum ≤ init, got init={init}, minimum={minimum}")
        self.log_scale = nn.Parameter(torch.tensor(math.log(1.0 / init)))
        self.minimum = float(minimum)

    def scale(self) -> Tensor:
        """The logit scale 1/τ (a scalar tensor with gradient while unclamped)."""
        return self.log_scale.exp().clamp_max(1.0 / self.minimum)

    @property
    def temperature(self) -> float:
        """τ as a float."""
        return float(1.0 / self.scale().detach())


def info_nce(scores: Tensor, logit_scale: Tensor | float, valid: Tensor | None = None) -> Tensor:
    """Per-sample InfoNCE with the positive in column 0.

    Args:
        scores: (B, M) similarity scores; column 0 is each sample's positive.
        logit_scale: 1/τ.
        valid: (B, M) bool, candidates that take part (column 0 must be True); None: all.

    Returns:
        (B,) `−log softmax(scores · scale)[:, 0]` over the valid candidates; 0 iff the positive takes all
        the probability mass, larger the more the negatives score against it.
    """
    logits = scores * logit_scale
    if valid is not None:
        if not bool(valid[:, 0].all()):
            raise ValueError("info_nce: the positive (column 0) must be a valid candidate of every sample")
        logits = logits.masked_fill(~valid, float("-inf"))
    return -torch.log_softmax(logits, dim=1)[:, 0]


def uncertainty_weighted(nce: Tensor, log_sigma2: Tensor) -> Tensor:
    """Mean over the batch of `exp(−u) · nce + u`, u = log σ² (B,): NCE / σ² + log σ²."""
    return (torch.exp(-log_sigma2) * nce + log_sigma2).mean()


def cell_cosine(G: Tensor, patches: Tensor) -> Tensor:
    """Per-cell cosine similarity φ between BEV features and sampled aerial patches.

    Args:
        G: (B, D, H_b, W_b) BEV features.
        patches: (B, K, D, H_b, W_b) aerial patches (`sample_patches`); all-zero cells give φ = 0.

    Returns:
        (B, K, H_b, W_b) cosines in [−1, 1].
    """
    G_unit = F.normalize(G, dim=1, eps=_EPS)
    P_unit = F.normalize(patches, dim=2, eps=_EPS)
    return (G_unit[:, None] * P_unit).sum(dim=2)


def _cell_weights(C_logits: Tensor, valid: Tensor, normalization: str) -> tuple[Tensor, Tensor]:
    """Per-cell weights (B, H_b·W_b) and denominators (B,) of the score, as in `score_poses`."""
    weight = torch.sigmoid(C_logits.flatten(1))
    if normalization == "valid_cells":
        mask = valid.flatten(1).to(weight.dtype)
        return weight * mask, mask.sum(dim=1).clamp_min(1.0)
    if normalization == "grid_cells":
        return weight, torch.full_like(weight[:, 0], float(weight.shape[1]))
    raise ValueError(f"normalization must be 'valid_cells' or 'grid_cells', got {normalization!r}")


def pairwise_patch_scores(G: Tensor, C_logits: Tensor, valid: Tensor, patches: Tensor, normalization: str) -> Tensor:
    """The score of every BEV against every patch (cross-batch scoring).

    Args:
        G: (B, D, H_b, W_b), C_logits: (B, 1, H_b, W_b), valid: (B, 1, H_b, W_b) — B BEVs.
        patches: (K, D, H_b, W_b) aerial patches, e.g. each sample's positive patch.
        normalization: "valid_cells" or "grid_cells", as `ModelConfig.score_normalization`.

    Returns:
        (B, K) scores: entry (b, k) is Σ_cells w_b · cos(G_b, patch_k) / Z_b, the same value
        `score_poses` gives BEV b at the pose patch k was sampled at (when b = k).
    """
    weight, denom = _cell_weights(C_logits, valid, normalization)  # (B, H·W), (B,)
    G_unit = F.normalize(G, dim=1, eps=_EPS).flatten(2)  # (B, D, H·W)
    P_unit = F.normalize(patches, dim=1, eps=_EPS).flatten(2)  # (K, D, H·W)
    return torch.einsum("bdc,kdc,bc->bk", G_unit, P_unit, weight) / denom[:, None]


def distinctiveness_target(phi_pos: Tensor, phi_hard: Tensor, pos_coeff: float = 10.0, margin_coeff: float = 2.0) -> Tensor:
    """`C* = sigmoid(c_p · φ⁺) · sigmoid(c_m · (φ⁺ − φ⁻_hard))`, elementwise (paper Eq. 6)."""
    return torch.sigmoid(pos_coeff * phi_pos) * torch.sigmoid(margin_coeff * (phi_pos - phi_hard))


def distinctiveness_loss(C_logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """BCE between sigmoid(C_logits) (B, 1, H, W) and `target` (B, H, W), averaged over valid cells (B, 1, H, W).

    Returns 0 (with a gradient path) when no cell is valid.
    """
    per_cell = F.binary_cross_entropy_with_logits(C_logits[:, 0], target, reduction="none")
    mask = valid[:, 0].to(per_cell.dtype)
    return (per_cell * mask).sum() / mask.sum().clamp_min(1.0)


@dataclass(frozen=True)
class LossTerms:
    """The parts of one batch's loss.

    Attributes:
        loss: the total (scalar, with gradient).
        match: the (uncertainty-weighted) InfoNCE term, detached.
        nce: (B,) per-sample InfoNCE, detached.
        distinct: the distinctiveness BCE, detached.
        distinct_floor: the entropy of the BCE's soft target over the same cells, the least the BCE can be;
            `distinct − distinct_floor` is the KL divergence of sigmoid(C) from the target (0 = learned).
        scores: (B, 1 + N) in-crop candidate scores (positive first), detached: the input of the metrics.
        cross_negatives: how many cross-batch negatives took part (over the batch).
        temperature: τ.
    """

    loss: Tensor
    match: Tensor
    nce: Tensor
    distinct: Tensor
    distinct_floor: Tensor
    scores: Tensor
    cross_negatives: int
    temperature: float


class BevPatchCriterion(nn.Module):
    """The training objective; holds the learnable temperature.

    Args:
        config: the loss settings.
    """

    def __init__(self, config: LossConfig) -> None:
        super().__init__()
        self.config = config.model_copy(deep=True)
        self.temperature = LearnableTemperature(config.temperature_init, config.temperature_min)

    def forward(
        self,
        net: BevPatchNet,
        bev: BevOutput,
        F_aerial: Tensor,
        poses_local: Tensor,
        T_local_feat: Tensor,
        cross_mask: Tensor | None = None,
    ) -> LossTerms:
        """The loss of a batch.

        Args:
            net: the network (its `score` and score normalisation).
            bev: the ground branch's output for B frames.
            F_aerial: (B, D, H_a, W_a) aerial features of each sample's crop.
            poses_local: (B, 1 + N, 3) candidates, row 0 the positive, map-local.
            T_local_feat: (B, 3, 3) feature pixel → map-local transform of each crop.
            cross_mask: (B, B) bool, sample k's positive is a negative of sample b
                (`negatives.cross_batch_negative_mask`); None: no cross-batch negatives.

        Returns:
            The loss terms. Computed in float32 whatever the autocast state, since τ ≈ 0.01 turns
            score errors of 1e-3 into logit errors of 0.1.
        """
        cfg = self.config
        device_type = F_aerial.device.type
        with torch.autocast(device_type, enabled=False):
            bev = replace(
                bev,
                G=bev.G.float(),
                C_logits=bev.C_logits.float(),
                log_sigma2=bev.log_sigma2.float(),
            )
            F_aerial = F_aerial.float()
            normalization = net.config.score_normalization
            bev_hw = tuple(bev.G.shape[-2:])
            # Matching: no gradient into C.
            bev_match = replace(bev, C_logits=bev.C_logits.detach())
            scores = net.score(bev_match, F_aerial, poses_local, T_local_feat)  # (B, 1 + N)
            positive_patches = sample_patches(F_aerial, poses_local[:, :1], T_local_feat, bev_hw, bev.res_m_per_px)[:, 0]
            logits, valid, cross_count = scores, None, 0
            if cross_mask is not None and bool(cross_mask.any()):
                cross = pairwise_patch_scores(bev.G, bev_match.C_logits, bev.valid, positive_patches, normalization)
                logits = torch.cat([scores, cross], dim=1)
                ones = torch.ones_like(scores, dtype=torch.bool)
                valid = torch.cat([ones, cross_mask.to(scores.device)], dim=1)
                cross_count = int(cross_mask.sum())
            scale = self.temperature.scale()
            nce = info_nce(logits, scale, valid)
            match = uncertainty_weighted(nce, bev.log_sigma2) if cfg.uncertainty_weighting else nce.mean()

            distinct = floor = torch.zeros((), device=F_aerial.device)
            if cfg.distinct_weight > 0:
                with torch.no_grad():
                    hard = scores[:, 1:].argmax(dim=1) + 1  # the highest-scoring in-crop negative
                    hard_pose = poses_local.gather(1, hard[:, None, None].expand(-1, 1, 3))
                    hard_patches = sample_patches(F_aerial, hard_pose, T_local_feat, bev_hw, bev.res_m_per_px)
                    phi = cell_cosine(bev.G, torch.cat([positive_patches[:, None], hard_patches], dim=1))
                    target = distinctiveness_target(phi[:, 0], phi[:, 1], cfg.distinct_pos_coeff, cfg.distinct_margin_coeff)
                    floor = distinctiveness_loss(torch.logit(target.clamp(1e-6, 1 - 1e-6))[:, None], target, bev.valid)
                distinct = distinctiveness_loss(bev.C_logits, target, bev.valid)
            loss = match + cfg.distinct_weight * distinct
        return LossTerms(
            loss=loss,
            match=match.detach(),
            nce=nce.detach(),
            distinct=distinct.detach(),
            distinct_floor=floor,
            scores=scores.detach(),
            cross_negatives=cross_count,
            temperature=float(1.0 / scale.detach()),
        )
