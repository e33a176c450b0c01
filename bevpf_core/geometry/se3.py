"""SE(3) ↔ SE(2): yaw from quaternions and 4×4 transforms, planar poses as 4×4, 3-D point transforms.

Convention:
    `T_a_b` maps coordinates in frame b into frame a: `p_a = R p_b + t`. Homogeneous 4×4 matrices
    are `[[R, t], [0, 1]]`. The yaw of a 3-D rotation is the heading of its rotated x axis projected
    on the x–y plane, `atan2(R₁₀, R₀₀)` — the first angle of the intrinsic z-y'-x'' (yaw, pitch,
    roll) decomposition; it is undefined only when the x axis points straight up or down.
    Quaternions are in **(x, y, z, w)** order (ROS `geometry_msgs/Quaternion`, scipy), not (w, x, y, z).
"""

from __future__ import annotations

import torch
from torch import Tensor

from bevpf_core.geometry.se2 import wrap_angle

__all__ = [
    "matrix4_from_se2",
    "se2_from_matrix4",
    "transform_points3",
    "yaw_from_quaternion",
]


def yaw_from_quaternion(qx: Tensor, qy: Tensor, qz: Tensor, qw: Tensor) -> Tensor:
    """Heading of a rotation given as a unit quaternion in (x, y, z, w) order.

    Args:
        qx, qy, qz, qw: (...) quaternion components (broadcast together). Non-unit quaternions are
            fine: the result does not depend on the norm.

    Returns:
        (...) yaw in `[-π, π)`: `atan2(2 (w z + x y), w² + x² − y² − z²)`.
    """
    qx, qy, qz, qw = torch.broadcast_tensors(*(torch.as_tensor(q) for q in (qx, qy, qz, qw)))
    num = 2.0 * (qw * qz + qx * qy)
    den = qw * qw + qx * qx - qy * qy - qz * qz  # = |q|² (1 − 2(y² + z²)) for a unit quaternion
    return wrap_angle(torch.atan2(num, den))


def se2_from_matrix4(T: Tensor) -> Tensor:
    """Planar poses `(x, y, yaw)` of 4×4 rigid transforms (z, roll and pitch are dropped).

    Args:
        T: (..., 4, 4) homogeneous transforms `T_a_b`.

    Returns:
        (..., 3) poses `(t_x, t_y, atan2(R₁₀, R₀₀))`.
    """
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {tuple(T.shape)}")
    yaw = torch.atan2(T[..., 1, 0], T[..., 0, 0])
    return torch.stack([T[..., 0, 3], T[..., 1, 3], wrap_angle(yaw)], dim=-1)


def matrix4_from_se2(pose: Tensor, z: Tensor | float = 0.0) -> Tensor:
    """4×4 transforms of planar poses: a rotation about z by θ and a translation `(x, y, z)`.

    Args:
        pose: (..., 3) poses `(x, y, θ)`.
        z: (...) or scalar height of the translation (metres).

    Returns:
        (..., 4, 4) homogeneous transforms.
    """
    if pose.ndim == 0 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (..., 3), got {tuple(pose.shape)}")
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    z = torch.as_tensor(z, dtype=pose.dtype, device=pose.device).expand_as(c)
    rows = [
        torch.stack([c, -s, zero, pose[..., 0]], dim=-1),
        torch.stack([s, c, zero, pose[..., 1]], dim=-1),
        torch.stack([zero, zero, one, z], dim=-1),
        torch.stack([zero, zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def transform_points3(T_a_b: Tensor, points_b: Tensor) -> Tensor:
    """Maps 3-D points from frame b into frame a.

    Args:
        T_a_b: (..., 4, 4) homogeneous transforms (leading dims broadcast against the points').
        points_b: (..., 3) points in frame b (any number of leading dims, e.g. (H, W, 3) or (N, 3)).

    Returns:
        (..., 3) points `R p + t` in frame a, in `points_b`'s dtype and device.
    """
    T_a_b = torch.as_tensor(T_a_b, dtype=points_b.dtype, device=points_b.device)
    if T_a_b.ndim < 2 or T_a_b.shape[-2:] != (4, 4):
        raise ValueError(f"T_a_b must have shape (..., 4, 4), got {tuple(T_a_b.shape)}")
    if points_b.ndim == 0 or points_b.shape[-1] != 3:
        raise ValueError(f"points_b must have shape (..., 3), got {tuple(points_b.shape)}")
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    if R.ndim == 2:  # one transform for all points: a plain matmul over the last axis
        return points_b @ R.transpose(-1, -2) + t
    return (R @ points_b[..., None])[..., 0] + t
