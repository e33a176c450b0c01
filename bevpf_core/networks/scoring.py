"""Matching score of each pose: distinctiveness-weighted cosine similarity between the BEV features G
and the aerial patch under the pose (paper Eq. 3; docs/design.md §3.2).

    s(x) = Σ_cells w · cos(G_cell, F[x]_cell) / Z,   w = sigmoid(C_logits)

with either `normalization="valid_cells"` (authors' code: w is zero off the valid cells, Z = number of
valid cells) or `"grid_cells"` (paper: every cell counts, Z = H_b·W_b). Cosines use L2-normalised
features after sampling, so an out-of-crop (all-zero) cell scores 0.

Only the cells that can count are sampled: under "valid_cells" the valid ones (often a tenth of the
grid), under "grid_cells" all. The per-frame constants (`scored_cells`) and the per-pose affines
(`pose_grid_affines`) are computed once; then particles are sampled and reduced a chunk at a time
(`chunk_size_for_budget`), so the (N, D, V) samples of all particles are never materialised. Under
autograd each chunk is recomputed in the backward pass (activation checkpointing), so training stays
within the budget too.

Why chunks stay small on CPU: a chunk's tensors larger than glibc's mmap threshold (≤ 32 MiB) are
mapped and unmapped on every allocation, so each chunk pays page faults on fresh memory and reads it
back from DRAM; chunks that fit the L2 cache avoid both. Measured on the lite model (1 709 valid cells
of 128², D = 16, 1 torch thread, 2-core Xeon with 2 MiB of L2 per core): at N = 1024, 256 MiB chunks
(~980 particles) took 82 000 minor page faults and 118 ms of system time per call, 2 MiB chunks
(7 particles) none; 256 MiB chunks cost 200 ms at N = 1024 and 1.6–3 s at N = 8192 (superlinear),
2 MiB chunks ≈ 50–65 µs per particle at every N (sampling ≈ 27 µs, cosine head ≈ 19 µs, grid ≈ 3 µs).

Why nothing a chunk allocates outlives it: below the mmap threshold glibc serves a chunk's tensors
from its heap, each 64-byte-aligned block cut from a free one larger by the alignment. A small
allocation left alive after a chunk — its scores kept in a list, or its `torch.utils.checkpoint` graph
node — settles in the hole the chunk's freed temporaries leave, the next chunk's temporaries no longer
fit there, and the heap grows by up to a chunk's working memory per chunk and stays resident once
freed. So the chunks write into one output allocated before the loop (`_score_chunks`), and under
autograd one graph node checkpoints them all (`_CheckpointedScores`). Measured on the lite model at
N = 4096 (the bench frame, 1 torch thread, 10 calls in a fresh process): forward + backward raised the
peak resident set by 214 MiB with a checkpoint per chunk (up to 580 MiB in other runs), by 14 MiB
now; inference by 3 MiB either way there, but on a fresh heap (N = 1024, 2 calls) by 70–80 MiB with a
list of chunk scores and by 1 MiB now (`tests/networks/test_scoring.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from bevpf_core.networks.patch_sampler import affine_grid_points, pose_grid_affines

__all__ = [
    "CPU_CHUNK_BYTES",
    "ScoreNormalization",
    "ScoredCells",
    "chunk_size_for_budget",
    "cosine_head",
    "sample_cells",
    "score_poses",
    "scored_cells",
]

ScoreNormalization = Literal["valid_cells", "grid_cells"]
_EPS = 1e-6

CPU_CHUNK_BYTES = 2 * 2**20
"""Cap of one chunk's working memory on a CPU device (see the module docstring for why)."""


@dataclass(frozen=True)
class ScoredCells:
    """The per-frame constants of scoring B frames: the cells that can count and what each contributes.

    Attributes:
        cells: (B, V, 2) float32 BEV cell indices (col, row) to sample, row-major per frame; frames
            with fewer scored cells than the batch's most are padded with cell 0 at zero weight.
        G_unit: (B, D, V) the L2-normalised BEV features at those cells.
        weight: (B, V) each cell's share of the score, w / Z (0 on padding cells).
    """

    cells: Tensor
    G_unit: Tensor
    weight: Tensor


def scored_cells(
    G: Tensor, C_logits: Tensor, valid: Tensor, normalization: ScoreNormalization, *, dtype: torch.dtype | None = None
) -> ScoredCells:
    """Gather the cells that can count in the score, with their unit features and weights.

    Args:
        G: (B, D, H_b, W_b) BEV features (any scale; normalised here).
        C_logits: (B, 1, H_b, W_b) distinctiveness logits.
        valid: (B, 1, H_b, W_b) bool, BEV cells with at least one lifted point.
        normalization: "valid_cells" (the valid cells, Z = their number; V = the most in the batch,
            at least 1) or "grid_cells" (all H_b·W_b cells, Z = H_b·W_b).
        dtype: dtype of `G_unit` and `weight` (the aerial features'); None: G's.

    Returns:
        The `ScoredCells`. A frame without valid cells gets zero weights (its scores are 0).
    """
    if normalization not in ("valid_cells", "grid_cells"):
        raise ValueError(f"normalization must be 'valid_cells' or 'grid_cells', got {normalization!r}")
    batch, channels, bev_h, bev_w = G.shape
    dtype = dtype or G.dtype
    flat = valid.reshape(batch, -1).to(torch.bool)  # (B, H_b·W_b)
    if normalization == "grid_cells":
        index = torch.arange(flat.shape[1], device=G.device).expand(batch, -1)
        real = torch.ones(batch, flat.shape[1], dtype=dtype, device=G.device)
        denom = torch.full((batch, 1), float(bev_h * bev_w), dtype=dtype, device=G.device)
    else:
        count = max(int(flat.sum(dim=1).max()), 1)
        order = torch.sort((~flat).to(torch.uint8), dim=1, stable=True).indices  # valid cells first, in order
        index = order[:, :count]  # (B, V)
        real = flat.gather(1, index).to(dtype)  # 0 on padding
        denom = real.sum(dim=1, keepdim=True).clamp_min(1)
    G_cells = G.to(dtype).flatten(2).gather(2, index[:, None].expand(-1, channels, -1))  # (B, D, V)
    # G / max(‖G‖, ε) as `F.normalize`, on the V gathered cells only (its strided norm over the whole
    # grid cost 1.8 ms at 128², D = 16); the clamp before the root keeps gradients at G = 0 finite.
    G_unit = G_cells / (G_cells * G_cells).sum(dim=1, keepdim=True).clamp_min(_EPS**2).sqrt()
    weight = torch.sigmoid(C_logits.flatten(1).to(dtype)).gather(1, index) * real / denom  # (B, V)
    cells = torch.stack([index % bev_w, index // bev_w], dim=-1).to(torch.float32)  # (B, V, 2) as (col, row)
    return ScoredCells(cells=cells, G_unit=G_unit, weight=weight)


def sample_cells(F_aerial: Tensor, grid: Tensor) -> Tensor:
    """Bilinear samples of F at the grid points, zero outside F (the patch sampler's read).

    Args:
        F_aerial: (B, D, H_a, W_a) aerial features.
        grid: (B, n, V, 2) `grid_sample` coordinates (`affine_grid_points`).

    Returns:
        (B, D, n, V) samples. `grid_sample` reads F in place at the n × V points (an n × V "image"):
        F is never repeated per particle.
    """
    return F.grid_sample(F_aerial, grid.to(F_aerial.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)


def cosine_head(samples: Tensor, G_unit: Tensor, weight: Tensor) -> Tensor:
    """The scoring head: Σ_cells weight · cos(G_cell, sample_cell) for each particle.

    Args:
        samples: (B, D, n, V) aerial samples (`sample_cells`).
        G_unit: (B, D, V) unit BEV features; weight: (B, V) w / Z (`ScoredCells`).

    Returns:
        (B, n) scores; an all-zero sample (outside the crop) has cosine 0.
    """
    # Broadcast products summed over D: on CPU these beat einsum / vector_norm, which fall back to many
    # tiny matrix products or a strided reduction here.
    dot = (samples * G_unit[:, :, None]).sum(dim=1)  # (B, n, V)
    norm = (samples * samples).sum(dim=1).clamp_min(_EPS**2).sqrt()  # max(‖f‖, ε), finite gradient at 0
    return ((dot / norm) @ weight[:, :, None])[..., 0]  # weighted sum over cells as one batched mat-vec


def _score_chunk(F_aerial: Tensor, A: Tensor, cells: Tensor, G_unit: Tensor, weight: Tensor) -> Tensor:
    return cosine_head(sample_cells(F_aerial, affine_grid_points(A, cells)), G_unit, weight)


def _score_chunks(F_aerial: Tensor, A: Tensor, cells: Tensor, G_unit: Tensor, weight: Tensor, chunk: int) -> Tensor:
    """(B, N) scores of the N poses' affines A (B, N, 2, 3), `chunk` poses at a time, without autograd.

    Each chunk writes into one output allocated before the loop, so nothing a chunk allocates outlives
    it (see the module docstring for why that keeps the heap flat).
    """
    scores = weight.new_empty(A.shape[:2])
    for start in range(0, A.shape[1], chunk):
        part = slice(start, start + chunk)
        scores[:, part] = _score_chunk(F_aerial, A[:, part], cells, G_unit, weight)
    return scores


class _CheckpointedScores(torch.autograd.Function):
    """`_score_chunks` under autograd, with activation checkpointing: the forward pass keeps only its
    inputs, and the backward pass recomputes one chunk at a time and accumulates its gradients into
    buffers allocated once.

    One graph node for all chunks: a `torch.utils.checkpoint` per chunk leaves that chunk's output and
    graph node alive after its freed temporaries, which fragments the heap as a list of chunk outputs
    does (module docstring). Not twice differentiable.
    """

    @staticmethod
    def forward(ctx, F_aerial: Tensor, A: Tensor, cells: Tensor, G_unit: Tensor, weight: Tensor, chunk: int) -> Tensor:
        ctx.save_for_backward(F_aerial, A, cells, G_unit, weight)
        ctx.chunk = chunk
        return _score_chunks(F_aerial, A, cells, G_unit, weight, chunk)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_scores: Tensor) -> tuple[Tensor | None, ...]:
        F_aerial, A, cells, G_unit, weight = ctx.saved_tensors
        need_F, need_A, _, need_G, need_w = ctx.needs_input_grad[:5]
        grad_F, grad_A, grad_G, grad_w = (
            torch.zeros_like(t) if need else None
            for t, need in ((F_aerial, need_F), (A, need_A), (G_unit, need_G), (weight, need_w))
        )
        # Detached leaves, so that each chunk's recomputed graph ends at them.
        F_leaf, G_leaf, w_leaf = (
            t.detach().requires_grad_(need) for t, need in ((F_aerial, need_F), (G_unit, need_G), (weight, need_w))
        )
        for start in range(0, A.shape[1], ctx.chunk):
            part = slice(start, start + ctx.chunk)
            A_leaf = A[:, part].detach().requires_grad_(need_A)  # the chunk's rows only
            with torch.enable_grad():
                chunk_scores = _score_chunk(F_leaf, A_leaf, cells, G_leaf, w_leaf)
            targets = (grad_F, None if grad_A is None else grad_A[:, part], grad_G, grad_w)
            leaves = (F_leaf, A_leaf, G_leaf, w_leaf)
            wanted = [(leaf, target) for leaf, target in zip(leaves, targets, strict=True) if target is not None]
            chunk_grads = torch.autograd.grad(chunk_scores, [leaf for leaf, _ in wanted], grad_scores[:, part])
            for (_, target), grad in zip(wanted, chunk_grads, strict=True):
                target += grad
        return grad_F, grad_A, None, grad_G, grad_w, None


def chunk_size_for_budget(
    memory_budget_bytes: float,
    *,
    batch: int,
    feature_dim: int,
    num_cells: int,
    element_size: int = 4,
    device: torch.device | str | None = None,
) -> int:
    """Particles per chunk so that one chunk's working tensors fit the budget.

    Per particle and scored cell a chunk holds the sampled feature (D values), about as much again in
    reduction temporaries, the sampling grid (2) and a few per-cell scalars (norm, dot, cosine, …).

    Args:
        memory_budget_bytes: the working memory one chunk may use.
        batch, feature_dim, num_cells: B, D and the scored cells V.
        element_size: bytes per value of the features.
        device: where the chunk runs; on a CPU device the budget is capped at `CPU_CHUNK_BYTES`
            (cache-sized chunks are faster there). None: no cap.

    Returns:
        The chunk size, at least 1.
    """
    if device is not None and torch.device(device).type == "cpu":
        memory_budget_bytes = min(memory_budget_bytes, CPU_CHUNK_BYTES)
    per_particle = batch * num_cells * (2 * feature_dim + 8) * element_size
    return max(1, int(memory_budget_bytes // per_particle))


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
        memory_budget_bytes: working memory of one chunk of particles (on CPU at most
            `CPU_CHUNK_BYTES`; see `chunk_size_for_budget`).

    Returns:
        (B, N) scores in [−1, 1]; 0 for a frame without valid cells under "valid_cells" and for a pose
        whose footprint lies wholly outside F.

    Convention: see `bevpf_core.networks.patch_sampler` (pose frame, BEV anchor, T_local_feat).
    """
    batch, channels, bev_h, bev_w = G.shape
    if F_aerial.shape[:2] != (batch, channels):
        raise ValueError(f"F_aerial must be (B={batch}, D={channels}, H_a, W_a), got {tuple(F_aerial.shape)}")
    if poses_local.ndim != 3 or poses_local.shape[0] != batch or poses_local.shape[2] != 3:
        raise ValueError(f"poses_local must be (B={batch}, N, 3), got {tuple(poses_local.shape)}")
    scored = scored_cells(G, C_logits, valid, normalization, dtype=F_aerial.dtype)
    A = pose_grid_affines(poses_local, T_local_feat, F_aerial.shape[-2:], (bev_h, bev_w), res_m_per_px)  # (B, N, 2, 3)
    chunk = chunk_size_for_budget(
        memory_budget_bytes,
        batch=batch,
        feature_dim=channels,
        num_cells=scored.cells.shape[1],
        element_size=F_aerial.element_size(),
        device=F_aerial.device,
    )
    inputs = (F_aerial, A, scored.cells, scored.G_unit, scored.weight)
    if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
        return _CheckpointedScores.apply(*inputs, chunk)
    return _score_chunks(*inputs, chunk)
