"""The BEV grid: where each cell lies in the robot frame. The one place this convention is written.

Convention:
    The grid has H_b × W_b square cells of `res_m_per_px` metres (the aerial map's resolution).
    Cell (row r, col c): row 0 is the farthest ahead, columns increase to the robot's RIGHT.
    The robot origin is the centre of cell (H_b − 1, W_b // 2) — the bottom-centre cell — and the
    centre of cell (r, c) is at robot coordinates (x forward, y left, metres)

        x = (H_b − 1 − r) · res,    y = (W_b // 2 − c) · res.

    A point belongs to the cell whose centre is nearest (each cell spans ±res/2 around its centre),
    so a point straight ahead at distance d falls in row H_b − 1 − round(d / res), column W_b // 2.
    The BEV mapper (splatting) and the patch sampler (reading the aerial map) both use these functions,
    so a BEV cell and its aerial sample are the same ground patch.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["bev_cell_centres", "bev_index_to_robot", "robot_to_bev_index"]


def bev_index_to_robot(height: int, width: int, res_m_per_px: Tensor) -> Tensor:
    """The affine map from cell indices `(col, row, 1)` to robot-frame `(x, y, 1)` (metres).

    Args:
        height, width: H_b, W_b.
        res_m_per_px: (...) cell size in metres (a tensor; its dtype and device are used).

    Returns:
        (..., 3, 3) matrices `T_robot_bev` with `[x, y, 1]ᵀ = T_robot_bev · [col, row, 1]ᵀ`.
    """
    res = res_m_per_px
    zero, one = torch.zeros_like(res), torch.ones_like(res)
    rows = [
        torch.stack([zero, -res, (height - 1) * res], dim=-1),  # x = (H_b − 1 − row) · res
        torch.stack([-res, zero, (width // 2) * res], dim=-1),  # y = (W_b // 2 − col) · res
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def bev_cell_centres(height: int, width: int, res_m_per_px: float, *, device=None, dtype=torch.float32) -> Tensor:
    """Robot-frame coordinates of every cell centre.

    Returns:
        (H_b, W_b, 2) tensor of (x forward, y left) metres.
    """
    rows = torch.arange(height, device=device, dtype=dtype)
    cols = torch.arange(width, device=device, dtype=dtype)
    x = (height - 1 - rows)[:, None].expand(height, width) * res_m_per_px
    y = (width // 2 - cols)[None, :].expand(height, width) * res_m_per_px
    return torch.stack([x, y], dim=-1)


def robot_to_bev_index(
    xy_robot: Tensor, height: int, width: int, res_m_per_px: Tensor | float
) -> tuple[Tensor, Tensor, Tensor]:
    """The cell of each robot-frame point.

    Args:
        xy_robot: (..., 2) points (x forward, y left) in metres.
        height, width: H_b, W_b.
        res_m_per_px: cell size, a float or a tensor broadcasting against `xy_robot[..., 0]`.

    Returns:
        row, col: (...) int64 cell indices (meaningful where `inside`).
        inside: (...) bool, the point falls inside the grid.
    """
    row = (height - 1) - torch.floor(xy_robot[..., 0] / res_m_per_px + 0.5).long()
    col = (width // 2) - torch.floor(xy_robot[..., 1] / res_m_per_px + 0.5).long()
    inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
    return row, col, inside
