"""Dead reckoning: the odometry-only baseline, and odometry increments.

Convention:
    Odometry poses `T_odom_robot` are in the odometry frame; `T_map_robot_0` is the robot's map pose
    at the first odometry sample. Dead reckoning anchors the odometry frame there:
    `T_map_robot_t = T_map_robot_0 ⊕ (T_odom_robot_0⁻¹ ⊕ T_odom_robot_t)`.
    Use float64 for long sequences (float32 loses millimetres over kilometres of accumulation).
    `dead_reckoning_utm` anchors in UTM: the SE(2) product runs about the anchor (easting and
    northing 0) and the anchor's UTM position is added afterwards in float64 numpy, so the
    10⁵–10⁷ m coordinates never enter the trigonometry.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from bevpf_core.geometry import se2

__all__ = ["dead_reckoning", "dead_reckoning_utm", "integrate_increments", "odometry_increments"]


def _check_sequence(name: str, poses: Tensor) -> None:
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"{name} must have shape (T, 3) = (x, y, theta), got {tuple(poses.shape)}")


def odometry_increments(odom_poses: Tensor) -> Tensor:
    """The SE(2) increments between consecutive odometry poses.

    Args:
        odom_poses: (T, 3) poses `T_odom_robot_t`.

    Returns:
        (T-1, 3) `u_t = T_odom_robot_{t-1}⁻¹ ⊕ T_odom_robot_t` for t = 1 … T-1 (in the robot frame
        at t-1).
    """
    _check_sequence("odom_poses", odom_poses)
    return se2.relative(odom_poses[:-1], odom_poses[1:])


def dead_reckoning(odom_poses: Tensor, T_map_robot_0: Tensor) -> Tensor:
    """Map poses of the robot from odometry alone, anchored at a known initial map pose.

    Args:
        odom_poses: (T, 3) poses `T_odom_robot_t`.
        T_map_robot_0: (3,) the map(-local) pose at t = 0.

    Returns:
        (T, 3) map poses `T_map_robot_0 ⊕ T_odom_robot_0⁻¹ ⊕ T_odom_robot_t` (exact: no step-by-step
        accumulation), in `odom_poses`' dtype.
    """
    _check_sequence("odom_poses", odom_poses)
    T_map_robot_0 = torch.as_tensor(T_map_robot_0, dtype=odom_poses.dtype, device=odom_poses.device)
    if T_map_robot_0.shape != (3,):
        raise ValueError(f"T_map_robot_0 must have shape (3,), got {tuple(T_map_robot_0.shape)}")
    T_robot0_robot = se2.relative(odom_poses[:1], odom_poses)  # (T, 3)
    return se2.compose(T_map_robot_0[None], T_robot0_robot)


def dead_reckoning_utm(anchor_utm: ArrayLike, anchor_odom: ArrayLike, odom_poses: ArrayLike) -> np.ndarray:
    """UTM poses of the robot from odometry alone, anchored at a known UTM pose.

    The odometry-only track a run compares its estimate with: the robot was at `anchor_utm` when
    the odometry read `anchor_odom`, and only odometry moves it from there.

    Args:
        anchor_utm: (3,) UTM pose `(E, N, θ)` at the anchor (e.g. the initial pose of a run).
        anchor_odom: (3,) the odometry pose `T_odom_robot` read at the anchor.
        odom_poses: (T, 3) odometry poses `T_odom_robot_t` (T may be 0).

    Returns:
        (T, 3) float64 UTM poses `anchor_utm ⊕ anchor_odom⁻¹ ⊕ T_odom_robot_t`, headings wrapped to
        `[-π, π)` (a non-finite anchor gives non-finite poses).

    Raises:
        ValueError: an anchor that is not (3,) or odometry that is not (T, 3) (the message names it).
    """
    anchor_utm = np.asarray(anchor_utm, dtype=np.float64)
    anchor_odom = np.asarray(anchor_odom, dtype=np.float64)
    odom_poses = np.asarray(odom_poses, dtype=np.float64)
    for name, anchor in (("anchor_utm", anchor_utm), ("anchor_odom", anchor_odom)):
        if anchor.shape != (3,):
            raise ValueError(f"{name} must have shape (3,) = (x, y, theta), got {anchor.shape}")
    if odom_poses.ndim != 2 or odom_poses.shape[1] != 3:
        raise ValueError(f"odom_poses must have shape (T, 3) = (x, y, theta), got {odom_poses.shape}")
    sequence = torch.from_numpy(np.vstack([anchor_odom, odom_poses]))
    about_anchor = torch.tensor([0.0, 0.0, anchor_utm[2]], dtype=torch.float64)
    poses = dead_reckoning(sequence, about_anchor).numpy()[1:]
    poses[:, :2] += anchor_utm[:2]
    return poses


def integrate_increments(T_map_robot_0: Tensor, increments: Tensor) -> Tensor:
    """Chains SE(2) increments from an initial pose, vectorised over the sequence.

    Headings accumulate as a cumulative sum; each translation is rotated by the heading before its
    step and summed (the exact SE(2) product, without a Python loop).

    Args:
        T_map_robot_0: (3,) initial pose.
        increments: (T, 3) increments `u_1 … u_T`, each in the robot frame before it.

    Returns:
        (T + 1, 3) poses `x_0, x_0 ⊕ u_1, x_0 ⊕ u_1 ⊕ u_2, …` (headings wrapped).
    """
    _check_sequence("increments", increments)
    x0 = torch.as_tensor(T_map_robot_0, dtype=increments.dtype, device=increments.device)
    if x0.shape != (3,):
        raise ValueError(f"T_map_robot_0 must have shape (3,), got {tuple(x0.shape)}")
    # Unwrapped heading before each step: θ_0, θ_0 + ω_1, …  (T + 1,)
    theta = torch.cat([x0[2:], x0[2] + torch.cumsum(increments[:, 2], dim=0)])
    cos_t, sin_t = torch.cos(theta[:-1]), torch.sin(theta[:-1])
    step_x = cos_t * increments[:, 0] - sin_t * increments[:, 1]  # (T,) translations in the map frame
    step_y = sin_t * increments[:, 0] + cos_t * increments[:, 1]
    x = torch.cat([x0[:1], x0[0] + torch.cumsum(step_x, dim=0)])
    y = torch.cat([x0[1:2], x0[1] + torch.cumsum(step_y, dim=0)])
    return torch.stack([x, y, se2.wrap_angle(theta)], dim=-1)
