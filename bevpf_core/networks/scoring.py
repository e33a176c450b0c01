"""Matching score of each pose: distinctiveness-weighted cosine similarity between the BEV features G
and the aerial patch under the pose (paper Eq. 3; DESIGN.md §3).

    s(x) = Σ_cells w · cos(G_cell, F[x]_cell) / Z,   w = sigmoid(C_logits)

with either `normalization="valid_cells"` (authors' code: w is zero off the valid cells, Z = number of
valid cells) or `"grid_cells"` (paper: every cell counts, Z = H_b·W_b). Cosines use L2-normalised
features after sampling, so an out-of-crop (all-zero) cell scores 0.

Only the cells that can count are sampled: under "valid_cells" the valid ones (often a small part of the
grid), under "grid_cells" all. Particles are sampled and reduced a chunk at a time, sized to a memory
budget, so the (N, D, H_b, W_b) tensor of all patches is never materialised; under autograd each chunk
is recomputed in the backward pass (activation checkpointing), so training stays within the budget too.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from bevpf_core.networks.patch_sampler import cell_sampling_grid

__all__ = ["ScoreNormalization", "chunk_size_for_budget", "score_poses"]

ScoreNormalization = Literal["valid_cells", "grid_cells"]
_EPS = 1e-6


def chunk_size_for_budget(
    memory_budget_bytes: float, *, batch: int, feature_dim: int, num_cells: int, element_size: int = 4
) -> int:
    """Particles per chunk so that one chunk's working tensors fit the budget.

    Per particle and scored cell a chunk holds the sampled feature (D values), about as much again in
    reduction temporaries, the sampling grid (2) and a few per-cell scalars (norm, dot, cosine, …).
    """
    per_particle = batch * num_cells * (2 * feature_dim + 8) * element_size
    return max(1, int(memory_budget_bytes // per_particle))


def _score_chunk(G_cells: Tensor, weight: Tensor, F_aerial: Tensor, grid: Tensor, denom: Tensor) -> Tensor:
    """(B, D, V), (B, V), (B, D, H_a, W_a), (B, n, V, 2), (B,) → (B, n) scores."""
    # grid_sample reads F in place at the n × V points (an n × V "image"); F is never repeated per particle.
    samples = F.grid_sample(F_aerial, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, D, n, V)
    # Broadcast products summed over D: on CPU these beat einsum / vector_norm, which fall back to
    # many tiny matrix products or a strided reduction here.
    dot = (samples * G_cells[:, :, None]).sum(dim=1)  # (B, n, V)
    norm = (samples * samples).sum(dim=1).clamp_min(_EPS**2).sqrt()  # max(‖f‖, ε), finite gradient at 0
    return ((dot / norm) * weight[:, None]).sum(dim=2) / denom[:, None]


def _scored_cells(valid: Tensor, all_cells: bool) -> tuple[Tensor, Tensor]:
    """Flat indices (B, V) of the cells to score and whether each is real (B, V) (padding is not).

    With `all_cells` every cell; otherwise the valid ones of each frame (row-major), padded to the
    largest count in the batch. Cells outside `valid` carry zero weight in "valid_cells" scoring, so
    sampling only the valid ones gives the same score for a fraction of the work.
    """
    batch = valid.shape[0]
    flat = valid.reshape(batch, -1)
    if all_cells:
        index = torch.arange(flat.shape[1], device=valid.device).expand(batch, -1)
        return index, torch.ones_like(flat)
    count = max(int(flat.sum(dim=1).max()), 1)
    order = torch.sort((~flat).to(torch.uint8), dim=1, stable=True).indices  # valid cells first, in order
    index = order[:, :count]
    return index, flat.gather(1, index)


def score_poses(
    G: Tensor,
    C_logits: Tensor,
    valid: Tensor,
    F_aerial: Tensor,
    poses_local: Tensor,
    T_local_feat: Tensor,
    res_m_per_px: Tensor,
    *,
    normalization: ScoreNormalization = "valid_cells",
    memory_budget_bytes: float = 256 * 2**20,
) -> Tensor:
    """Score every pose against the BEV.

    Args:
        G: (B, D, H_b, W_b) BEV features (any scale; normalised here).
        C_logits: (B, 1, H_b, W_b) distinctiveness logits.
        valid: (B, 1, H_b, W_b) bool, BEV cells with at least one lifted point.
        F_aerial: (B, D, H_a, W_a) aerial feature map.
        poses_local: (B, N, 3) poses (x, y, θ) in map-local metres / radians.
        T_local_feat: (B, 3, 3) feature pixel → map-local transform
            (`bevpf_core.networks.patch_sampler.feature_transform`).
        res_m_per_px: (B,) BEV cell size in metres.
        normalization: "valid_cells" (authors' code; only valid cells are sampled) or "grid_cells"
            (paper Eq. 3; every cell is sampled).
        memory_budget_bytes: working memory of one chunk of particles.

    Returns:
        (B, N) scores in [−1, 1]; 0 for a frame without valid cells under "valid_cells".

    Convention: see `bevpf_core.networks.patch_sampler` (pose frame, BEV anchor, T_local_feat).
    """
    batch, channels, bev_h, bev_w = G.shape
    num = poses_local.shape[1] if poses_local.ndim == 3 else 0
    if F_aerial.shape[:2] != (batch, channels):
        raise ValueError(f"F_aerial must be (B={batch}, D={channels}, H_a, W_a), got {tuple(F_aerial.shape)}")
    if poses_local.ndim != 3 or poses_local.shape[0] != batch or poses_local.shape[2] != 3:
        raise ValueError(f"poses_local must be (B={batch}, N, 3), got {tuple(poses_local.shape)}")
    if normalization not in ("valid_cells", "grid_cells"):
        raise ValueError(f"normalization must be 'valid_cells' or 'grid_cells', got {normalization!r}")
    index, real = _scored_cells(valid, all_cells=normalization == "grid_cells")  # (B, V) each
    G_unit = F.normalize(G, dim=1, eps=_EPS).to(F_aerial.dtype).flatten(2)  # (B, D, H_b·W_b)
    G_cells = G_unit.gather(2, index[:, None].expand(-1, channels, -1))  # (B, D, V)
    weight = torch.sigmoid(C_logits.flatten(1).to(F_aerial.dtype)).gather(1, index) * real  # (B, V)
    if normalization == "valid_cells":
        denom = real.sum(dim=1).clamp_min(1).to(weight.dtype)
    else:
        denom = torch.full((batch,), float(bev_h * bev_w), dtype=weight.dtype, device=weight.device)
    cells = torch.stack([index % bev_w, index // bev_w], dim=-1).to(torch.float32)  # (B, V, 2) as (col, row)
    chunk = chunk_size_for_budget(
        memory_budget_bytes,
        batch=batch,
        feature_dim=channels,
        num_cells=index.shape[1],
        element_size=F_aerial.element_size(),
    )
    recompute = torch.is_grad_enabled() and any(t.requires_grad for t in (G, C_logits, F_aerial))
    scores = []
    for start in range(0, num, chunk):
        grid = cell_sampling_grid(
            poses_local[:, start : start + chunk],
            T_local_feat,
            F_aerial.shape[-2:],
            (bev_h, bev_w),
            res_m_per_px,
            cells,
        ).to(F_aerial.dtype)  # (B, n, V, 2)
        if recompute:
            scores.append(checkpoint(_score_chunk, G_cells, weight, F_aerial, grid, denom, use_reentrant=False))
        else:
            scores.append(_score_chunk(G_cells, weight, F_aerial, grid, denom))
    return torch.cat(scores, dim=1) if scores else G.new_zeros(batch, 0)
