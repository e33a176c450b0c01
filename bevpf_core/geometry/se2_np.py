"""SE(2) on the host: the angle wrap, the group laws and the heading of a quaternion, as float64 numpy.

The numpy twin of `bevpf_core.geometry.se2` for host-side poses (UTM trajectories, odometry
streams, sampled training poses), which stay float64 numpy and never need a tensor. Same
convention as `se2`: a pose is `(x, y, θ)`, `compose(T_a_b, T_b_c) = T_a_c`, headings wrapped to
`[-π, π)`. `wrap_angle` here and `se2.wrap_angle` on float64 tensors agree bit for bit; the group
laws agree with `se2`'s to rounding (numpy's and torch's `sin`/`cos` may differ in the last bit).
`yaw_from_quaternion` is the numpy twin of `se3.yaw_from_quaternion` (the heading of a 3-D pose read
from a TUM file, a TartanDrive CSV or a ROS pose message); the two agree to rounding (`arctan2`).

Usage::

    from bevpf_core.geometry import se2_np
    T_int_raw = se2_np.compose(T_int_last, se2_np.inverse(T_raw_first))
    dyaw = float(se2_np.wrap_angle(theta_b - theta_a))
    theta = se2_np.yaw_from_quaternion(q[:, 0], q[:, 1], q[:, 2], q[:, 3])   # (x, y, z, w) order
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["compose", "inverse", "relative", "wrap_angle", "yaw_from_quaternion"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle_rad: ArrayLike) -> np.ndarray:
    """Wraps angles to `[-π, π)`, exactly as `se2.wrap_angle` does for float64 tensors.

    Args:
        angle_rad: (...) angles in radians (a scalar, list or array of any real dtype).

    Returns:
        (...) float64 array (0-d for a scalar) of the same angles in `[-π, π)`; angles already in range
        are returned unchanged, bit for bit, so wrapping is idempotent and files round-trip exactly.
        `+π` becomes `-π`; NaN stays NaN.
    """
    angle = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(angle + math.pi, _TWO_PI) - math.pi
    wrapped = np.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)  # mod can round up to 2π
    return np.where((angle >= -math.pi) & (angle < math.pi), angle, wrapped)


def _as_pose(name: str, pose: ArrayLike) -> np.ndarray:
    array = np.asarray(pose, dtype=np.float64)
    if array.ndim == 0 or array.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) = (x, y, theta), got {array.shape}")
    return array


def compose(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """`a ⊕ b`: the pose `b`, expressed in frame `a`, mapped into `a`'s parent frame.

    Args:
        a: (..., 3) poses `T_w_a`.
        b: (..., 3) poses `T_a_b`; broadcasts against `a`.

    Returns:
        (..., 3) float64 poses `T_w_b`, heading wrapped to `[-π, π)`.

    Raises:
        ValueError: a pose whose last dimension is not 3.
    """
    a, b = _as_pose("a", a), _as_pose("b", b)
    cos_a, sin_a = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + cos_a * b[..., 0] - sin_a * b[..., 1]
    y = a[..., 1] + sin_a * b[..., 0] + cos_a * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: ArrayLike) -> np.ndarray:
    """The inverse pose: `compose(inverse(a), a) = compose(a, inverse(a)) = identity`.

    Args:
        a: (..., 3) poses `T_w_a`.

    Returns:
        (..., 3) float64 poses `T_a_w`.

    Raises:
        ValueError: a pose whose last dimension is not 3.
    """
    a = _as_pose("a", a)
    cos_a, sin_a = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(cos_a * a[..., 0] + sin_a * a[..., 1])
    y = sin_a * a[..., 0] - cos_a * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def relative(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """`inverse(a) ⊕ b` ("between"): the pose of `b` seen from `a`, e.g. an odometry increment.

    Computed directly (rotate the translation difference), which is more accurate than composing the
    inverse when `a` and `b` are far from the origin (UTM poses).

    Args:
        a: (..., 3) poses `T_w_a`.
        b: (..., 3) poses `T_w_b`; broadcasts against `a`.

    Returns:
        (..., 3) float64 poses `T_a_b`.

    Raises:
        ValueError: a pose whose last dimension is not 3.
    """
    a, b = _as_pose("a", a), _as_pose("b", b)
    cos_a, sin_a = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    x = cos_a * dx + sin_a * dy
    y = -sin_a * dx + cos_a * dy
    return np.stack([x, y, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def yaw_from_quaternion(qx: ArrayLike, qy: ArrayLike, qz: ArrayLike, qw: ArrayLike) -> np.ndarray:
    """Heading of rotations given as quaternions in (x, y, z, w) order, as `se3.yaw_from_quaternion`.

    The yaw is the heading of the rotated x axis projected on the x–y plane, `atan2(R₁₀, R₀₀)`: the
    first angle of the intrinsic z-y'-x'' (yaw, pitch, roll) decomposition.

    Args:
        qx, qy, qz, qw: (...) quaternion components (scalars or arrays, broadcast together). Non-unit
            quaternions are fine: the result does not depend on the sign and, up to rounding, not on
            the norm.

    Returns:
        (...) float64 yaw (0-d for scalars) in `[-π, π)`: `atan2(2 (w z + x y), w² + x² − y² − z²)`.
    """
    qx, qy, qz, qw = (np.asarray(q, dtype=np.float64) for q in (qx, qy, qz, qw))
    num = 2.0 * (qw * qz + qx * qy)
    den = qw * qw + qx * qx - qy * qy - qz * qz  # = |q|² (1 − 2(y² + z²)) for a unit quaternion
    return wrap_angle(np.arctan2(num, den))
