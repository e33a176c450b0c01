"""Pinhole camera: projection, back-projection, depth images to point clouds.

Convention:
    Camera optical frame: z forward (along the optical axis), x right, y down (ROS REP 103 / OpenCV).
    Pixel coordinates `(u, v)`: u along the image columns, v along the rows, **pixel centres at
    integer coordinates** (pixel `(col, row)` is centred at `u = col, v = row`), as OpenCV and ROS
    `CameraInfo` intrinsics assume. `K = [[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]]` (any skew `s`).
    Depth is the z coordinate in the optical frame (metres), not the distance along the ray.
    `T_robot_camera` maps optical-frame coordinates into the robot frame (x forward, y left, z up).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from bevpf_core.geometry.se3 import transform_points3

__all__ = ["backproject", "backproject_depth_image", "camera_to_robot", "project"]


def _as_matrix(name: str, value: Tensor | np.ndarray, like: Tensor, size: int) -> Tensor:
    matrix = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if matrix.ndim < 2 or matrix.shape[-2:] != (size, size):
        raise ValueError(f"{name} must have shape (..., {size}, {size}), got {tuple(matrix.shape)}")
    return matrix


def project(points_cam: Tensor, K: Tensor | np.ndarray, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Projects points in the camera optical frame to pixel coordinates.

    Args:
        points_cam: (..., 3) points in the optical frame (metres).
        K: (3, 3) or (..., 3, 3) intrinsics (broadcast against the points' leading dims).
        eps: depths below this are clamped to it before the division, so `uv` stays finite.

    Returns:
        uv: (..., 2) pixel coordinates; only meaningful where `depth > 0` (points behind the
            camera or on its plane get finite but meaningless values: mask them with `depth > 0`).
        depth: (...) the z coordinate of each point (metres).
    """
    if points_cam.ndim == 0 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must have shape (..., 3), got {tuple(points_cam.shape)}")
    K = _as_matrix("K", K, points_cam, 3)
    depth = points_cam[..., 2]
    z = depth.clamp_min(eps)[..., None]
    normalised = torch.cat([points_cam[..., :2] / z, torch.ones_like(z)], dim=-1)  # (..., 3) on z = 1
    uvw = (K @ normalised[..., None])[..., 0]  # (..., 3); last row of K is (0, 0, 1)
    return uvw[..., :2], depth


def backproject(uv: Tensor, depth: Tensor, K: Tensor | np.ndarray) -> Tensor:
    """Lifts pixels with known depth to points in the camera optical frame.

    Args:
        uv: (..., 2) pixel coordinates.
        depth: (...) z depth in metres (broadcasts against `uv`'s leading dims).
        K: (3, 3) or (..., 3, 3) pinhole intrinsics (upper triangular, last row (0, 0, 1)).

    Returns:
        (..., 3) points `depth · K⁻¹ (u, v, 1)`.
    """
    if uv.ndim == 0 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {tuple(uv.shape)}")
    K = _as_matrix("K", K, uv, 3)
    fx, skew, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]  # (..., 1) each
    fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
    # K is upper triangular with K[2] = (0, 0, 1): invert it in closed form (no per-pixel solve).
    y_n = (uv[..., 1:] - cy) / fy
    x_n = (uv[..., :1] - cx - skew * y_n) / fx
    rays = torch.cat([x_n, y_n, torch.ones_like(x_n)], dim=-1)  # (..., 3) on the plane z = 1
    return rays * torch.as_tensor(depth, dtype=uv.dtype, device=uv.device)[..., None]


def backproject_depth_image(depth_m: Tensor, K: Tensor | np.ndarray) -> Tensor:
    """Back-projects every pixel of a depth image into the camera optical frame.

    Args:
        depth_m: (..., H, W) z depth in metres; 0, negative or non-finite values are invalid.
        K: (3, 3) or (..., 3, 3) intrinsics of that image.

    Returns:
        (..., H, W, 3) points in the optical frame; invalid pixels give `(0, 0, 0)` (select valid
        points with `depth_m > 0`, which is False for NaN).
    """
    if depth_m.ndim < 2:
        raise ValueError(f"depth_m must have shape (..., H, W), got {tuple(depth_m.shape)}")
    if not depth_m.dtype.is_floating_point:
        raise TypeError(f"depth_m must be a floating tensor in metres, got {depth_m.dtype}")
    K = _as_matrix("K", K, depth_m, 3)
    height, width = depth_m.shape[-2:]
    rows = torch.arange(height, dtype=depth_m.dtype, device=depth_m.device)
    cols = torch.arange(width, dtype=depth_m.dtype, device=depth_m.device)
    v, u = torch.meshgrid(rows, cols, indexing="ij")  # (H, W) each: pixel centres at integers
    uv = torch.stack([u, v], dim=-1)  # (H, W, 2)
    if K.ndim > 2:
        K = K[..., None, None, :, :]  # (..., 1, 1, 3, 3): one K per image, shared by its pixels
    valid = torch.isfinite(depth_m) & (depth_m > 0)
    depth_valid = torch.where(valid, depth_m, torch.zeros_like(depth_m))
    return backproject(uv, depth_valid, K)


def camera_to_robot(points_cam: Tensor, T_robot_camera: Tensor | np.ndarray) -> Tensor:
    """Moves points from the camera optical frame into the robot frame.

    Args:
        points_cam: (..., 3) points in the optical frame (z forward, x right, y down).
        T_robot_camera: (4, 4) camera extrinsic (e.g. `Frame.T_robot_camera`, float64 numpy is fine;
            it is cast to the points' dtype and device).

    Returns:
        (..., 3) points in the robot frame (x forward, y left, z up).
    """
    return transform_points3(T_robot_camera, points_cam)
