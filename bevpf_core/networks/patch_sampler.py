"""Patch sampler: read the aerial feature map F under each particle's BEV footprint (paper Sec. III-B).

For each pose an affine sampling grid is built: the BEV grid (bottom-centre anchored at the particle's
position, rotated by its heading) mapped into F's pixels. `grid_sample` reads F bilinearly with zero
padding, so cells outside the crop read 0.

Convention:
    Poses (x, y, θ) are in map-local metres (x east, y north), θ counter-clockwise from east.
    `T_local_feat` (3×3 affine) maps continuous feature-map pixel coordinates (col, row) — pixel (c, r)
    centred at (c + 0.5, r + 0.5) — to map-local metres; see `feature_transform`.
    BEV cells follow `bevpf_core.networks.bev_grid`: cell (H_b − 1, W_b // 2) sits on the particle and
    columns increase to the particle's right.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from bevpf_core.networks.bev_grid import bev_index_to_robot

__all__ = [
    "affine_grid_points",
    "cell_sampling_grid",
    "feature_transform",
    "patch_grid",
    "pose_grid_affines",
    "sample_patches",
]


def feature_transform(T_local_crop: Tensor, stride: int = 4) -> Tensor:
    """The pixel → map-local transform of a feature map at 1/`stride` of its crop.

    Args:
        T_local_crop: (..., 3, 3) crop pixel (col, row) → map-local metres (continuous pixel
            coordinates, pixel centres at +0.5).
        stride: crop pixels per feature pixel (4 for the aerial encoder).

    Returns:
        (..., 3, 3) `T_local_feat = T_local_crop · diag(stride, stride, 1)`: feature pixel (c, r) covers
        crop pixels [stride·c, stride·(c + 1)), so continuous feature coordinates are crop ones / stride.
    """
    scale = torch.diag(
        torch.tensor([float(stride), float(stride), 1.0], dtype=T_local_crop.dtype, device=T_local_crop.device)
    )
    return T_local_crop @ scale


def _local_from_pose(poses: Tensor) -> Tensor:
    """(..., 3) poses → (..., 3, 3) `T_local_robot`."""
    cos, sin = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
    zero, one = torch.zeros_like(cos), torch.ones_like(cos)
    return torch.stack(
        [
            torch.stack([cos, -sin, poses[..., 0]], dim=-1),
            torch.stack([sin, cos, poses[..., 1]], dim=-1),
            torch.stack([zero, zero, one], dim=-1),
        ],
        dim=-2,
    )


def pose_grid_affines(
    poses_local: Tensor,
    T_local_feat: Tensor,
    feature_hw: tuple[int, int],
    bev_hw: tuple[int, int],
    res_m_per_px: Tensor,
) -> Tensor:
    """Per pose, the affine map from BEV cell indices to `grid_sample` coordinates in F.

    Args:
        poses_local: (B, N, 3) particle poses (x, y, θ) in map-local metres / radians.
        T_local_feat: (B, 3, 3) feature pixel → map-local transform of each F.
        feature_hw: (H_a, W_a) of F.
        bev_hw: (H_b, W_b) of the BEV grid.
        res_m_per_px: (B,) BEV cell size in metres.

    Returns:
        (B, N, 2, 3) float32 `A` with `(g_x, g_y) = A · (col, row, 1)` for BEV cell (col, row), in
        `grid_sample`'s normalised frame (`align_corners=False`: −1 and +1 are F's outer pixel edges).
    """
    feat_h, feat_w = feature_hw
    bev_h, bev_w = bev_hw
    f64 = dict(dtype=torch.float64, device=poses_local.device)
    # The whole chain (cell index → robot → local → feature pixel → normalised) is one affine per pose;
    # compose it in float64 so that large local coordinates cost no precision.
    T_norm_feat = torch.tensor([[2.0 / feat_w, 0.0, -1.0], [0.0, 2.0 / feat_h, -1.0], [0.0, 0.0, 1.0]], **f64)
    T_feat_local = torch.linalg.inv(T_local_feat.to(**f64))  # (B, 3, 3)
    T_local_robot = _local_from_pose(poses_local.to(**f64))  # (B, N, 3, 3)
    T_robot_bev = bev_index_to_robot(bev_h, bev_w, res_m_per_px.to(**f64))  # (B, 3, 3)
    A = (T_norm_feat @ T_feat_local)[:, None] @ T_local_robot @ T_robot_bev[:, None]  # (B, N, 3, 3)
    return A[..., :2, :].to(torch.float32)


def affine_grid_points(A: Tensor, cells: Tensor) -> Tensor:
    """Apply per-pose affines to BEV cells: the `grid_sample` grid of those cells for every pose.

    Args:
        A: (B, N, 2, 3) float32 affines (`pose_grid_affines`).
        cells: (B, V, 2) or (V, 2) BEV cell indices (col, row), as floats.

    Returns:
        (B, N, V, 2) float32 coordinates (g_x, g_y).
    """
    cells = cells.to(A).expand(A.shape[0], -1, -1) if cells.ndim == 2 else cells.to(A)
    # einsum measured ~4× faster than matmul or broadcast products for these (2 × 2) · (V × 2) shapes on CPU.
    return torch.einsum("bnij,bvj->bnvi", A[..., :2], cells) + A[:, :, None, :, 2]


def cell_sampling_grid(
    poses_local: Tensor,
    T_local_feat: Tensor,
    feature_hw: tuple[int, int],
    bev_hw: tuple[int, int],
    res_m_per_px: Tensor,
    cells: Tensor,
) -> Tensor:
    """`grid_sample` coordinates in F of chosen BEV cells, for every pose.

    Args:
        poses_local, T_local_feat, feature_hw, bev_hw, res_m_per_px: as `pose_grid_affines`.
        cells: (B, V, 2) or (V, 2) BEV cell indices (col, row), as floats.

    Returns:
        (B, N, V, 2) float32 coordinates in `grid_sample`'s normalised frame (`align_corners=False`:
        −1 and +1 are F's outer pixel edges).
    """
    A = pose_grid_affines(poses_local, T_local_feat, feature_hw, bev_hw, res_m_per_px)
    return affine_grid_points(A, cells)


def patch_grid(
    poses_local: Tensor,
    T_local_feat: Tensor,
    feature_hw: tuple[int, int],
    bev_hw: tuple[int, int],
    res_m_per_px: Tensor,
) -> Tensor:
    """Per-pose `grid_sample` grids of the whole BEV footprint in F.

    Args: as `cell_sampling_grid`, without `cells`.

    Returns:
        (B, N, H_b, W_b, 2) float32 grids in `grid_sample`'s normalised coordinates.
    """
    bev_h, bev_w = bev_hw
    row, col = torch.meshgrid(
        torch.arange(bev_h, dtype=torch.float32, device=poses_local.device),
        torch.arange(bev_w, dtype=torch.float32, device=poses_local.device),
        indexing="ij",
    )
    cells = torch.stack([col, row], dim=-1).reshape(-1, 2)  # (H_b·W_b, 2) row-major
    grid = cell_sampling_grid(poses_local, T_local_feat, feature_hw, bev_hw, res_m_per_px, cells)
    return grid.reshape(*grid.shape[:2], bev_h, bev_w, 2)


def sample_patches(
    F_aerial: Tensor,
    poses_local: Tensor,
    T_local_feat: Tensor,
    bev_hw: tuple[int, int],
    res_m_per_px: Tensor,
) -> Tensor:
    """Bilinearly sample one BEV-shaped patch of F per pose (zero outside the crop).

    Materialises (B, N, D, H_b, W_b): for the few poses of a training step. To score many particles use
    `bevpf_core.networks.scoring.score_poses`, which never holds all patches at once.

    Args:
        F_aerial: (B, D, H_a, W_a) aerial feature map.
        poses_local: (B, N, 3) poses in map-local metres / radians.
        T_local_feat: (B, 3, 3) feature pixel → map-local transform.
        bev_hw: (H_b, W_b).
        res_m_per_px: (B,) BEV cell size in metres.

    Returns:
        (B, N, D, H_b, W_b) patches; patch cell (r, c) is F at the ground point of BEV cell (r, c).
    """
    batch, channels = F_aerial.shape[:2]
    num = poses_local.shape[1]
    bev_h, bev_w = bev_hw
    grid = patch_grid(poses_local, T_local_feat, F_aerial.shape[-2:], bev_hw, res_m_per_px)
    # All N patches of a batch element as one tall image: F is read in place, never repeated N times.
    out = F.grid_sample(
        F_aerial,
        grid.reshape(batch, num * bev_h, bev_w, 2).to(F_aerial.dtype),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )  # (B, D, N·H_b, W_b)
    return out.reshape(batch, channels, num, bev_h, bev_w).transpose(1, 2)
