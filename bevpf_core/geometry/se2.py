"""Batched SE(2) as pure functions over `(..., 3)` tensors.

A pose is `(x, y, θ)`: a translation in metres and a heading in radians, counter-clockwise, wrapped
to `[-π, π)`. Every function broadcasts over the leading dimensions `...`, keeps the input's dtype
and device, and is differentiable (float64 `torch.autograd.gradcheck` passes, including at θ = 0).
Host-side float64 numpy poses (UTM tracks, odometry streams) use the twin `se2_np`, whose
`wrap_angle` agrees with this one bit for bit.

Convention:
    `compose(T_a_b, T_b_c) = T_a_c`: the pose `b` is applied in the frame of `a` ("a ⊕ b"). As a
    homogeneous matrix a pose is `[[cos θ, -sin θ, x], [sin θ, cos θ, y], [0, 0, 1]]`, so `compose`
    is the matrix product and `transform_points(T_a_b, p_b) = p_a`.
    The tangent vector of se(2) is `(v_x, v_y, ω)`; `exp` is the group exponential (the V-matrix
    form, not `x + v`), so `exp(t · ξ)` for t ∈ [0, 1] is a constant-curvature arc.
    The odometry increment between two poses is `relative(T_odom_prev, T_odom_curr)`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "compose",
    "exp",
    "identity",
    "interpolate",
    "inverse",
    "log",
    "matrix3_from_se2",
    "relative",
    "se2_from_matrix3",
    "transform_points",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi


def _check_pose(name: str, pose: Tensor) -> None:
    if not isinstance(pose, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., 3), got {type(pose).__name__}")
    if pose.ndim == 0 or pose.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) = (x, y, theta), got {tuple(pose.shape)}")


def _small_angle_threshold(dtype: torch.dtype) -> float:
    # Below this |ω| the closed forms lose precision (and their gradients divide by ~0), so the Taylor
    # series is used. eps^(1/4) keeps the dropped O(ω^6) term far below eps and the closed form's
    # rounding error (~eps/ω) small: 1.2e-4 for float64, 1.9e-2 for float32.
    return float(torch.finfo(dtype).eps) ** 0.25 if dtype.is_floating_point else 1e-4


def wrap_angle(angle_rad: Tensor) -> Tensor:
    """Wraps angles to `[-π, π)`.

    Args:
        angle_rad: (...) angles in radians, any floating dtype.

    Returns:
        (...) the same angles in `[-π, π)`; angles already in range are returned unchanged
        (gradient 1 everywhere except at the wrap points).
    """
    wrapped = torch.remainder(angle_rad + math.pi, _TWO_PI) - math.pi
    # Rounding can land exactly on +π (e.g. remainder of a tiny negative number returns 2π).
    wrapped = torch.where(wrapped >= math.pi, wrapped - _TWO_PI, wrapped)
    # Angles already in range pass through bit for bit (the shift by π above would round them).
    in_range = (angle_rad >= -math.pi) & (angle_rad < math.pi)
    return torch.where(in_range, angle_rad, wrapped)


def identity(*batch_shape: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
    """The identity pose, `(*batch_shape, 3)` zeros."""
    return torch.zeros(*batch_shape, 3, dtype=dtype, device=device)


def compose(a: Tensor, b: Tensor) -> Tensor:
    """`a ⊕ b`: the pose `b`, expressed in frame `a`, mapped into `a`'s parent frame.

    Args:
        a: (..., 3) poses `T_w_a`.
        b: (..., 3) poses `T_a_b`; broadcasts against `a`.

    Returns:
        (..., 3) poses `T_w_b`, heading wrapped to `[-π, π)`.
    """
    _check_pose("a", a)
    _check_pose("b", b)
    cos_a, sin_a = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = a[..., 0] + cos_a * b[..., 0] - sin_a * b[..., 1]
    y = a[..., 1] + sin_a * b[..., 0] + cos_a * b[..., 1]
    theta = wrap_angle(a[..., 2] + b[..., 2])
    return torch.stack([x, y, theta], dim=-1)


def inverse(a: Tensor) -> Tensor:
    """The inverse pose: `compose(inverse(a), a) = compose(a, inverse(a)) = identity`.

    Args:
        a: (..., 3) poses `T_w_a`.

    Returns:
        (..., 3) poses `T_a_w`.
    """
    _check_pose("a", a)
    cos_a, sin_a = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = -(cos_a * a[..., 0] + sin_a * a[..., 1])
    y = sin_a * a[..., 0] - cos_a * a[..., 1]
    return torch.stack([x, y, wrap_angle(-a[..., 2])], dim=-1)


def relative(a: Tensor, b: Tensor) -> Tensor:
    """`inverse(a) ⊕ b` ("between"): the pose of `b` seen from `a`.

    Computed directly (rotate the translation difference), which is more accurate than composing the
    inverse when `a` and `b` are far from the origin.

    Args:
        a: (..., 3) poses `T_w_a`.
        b: (..., 3) poses `T_w_b`; broadcasts against `a`.

    Returns:
        (..., 3) poses `T_a_b`.
    """
    _check_pose("a", a)
    _check_pose("b", b)
    cos_a, sin_a = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    x = cos_a * dx + sin_a * dy
    y = -sin_a * dx + cos_a * dy
    return torch.stack([x, y, wrap_angle(b[..., 2] - a[..., 2])], dim=-1)


def _v_coefficients(omega: Tensor) -> tuple[Tensor, Tensor]:
    """`A = sin ω / ω`, `B = (1 - cos ω) / ω` of the V matrix `[[A, -B], [B, A]]`, stable at ω → 0."""
    small = omega.abs() < _small_angle_threshold(omega.dtype)
    # Keep the unused branch finite so that torch.where does not propagate NaN gradients.
    omega_safe = torch.where(small, torch.ones_like(omega), omega)
    a_exact = torch.sin(omega_safe) / omega_safe
    b_exact = 2.0 * torch.sin(0.5 * omega_safe) ** 2 / omega_safe  # 1 - cos ω = 2 sin²(ω/2): no cancellation
    w2 = omega * omega
    a_taylor = 1.0 - w2 / 6.0 + w2 * w2 / 120.0
    b_taylor = omega * (0.5 - w2 / 24.0 + w2 * w2 / 720.0)
    return torch.where(small, a_taylor, a_exact), torch.where(small, b_taylor, b_exact)


def exp(tangent: Tensor) -> Tensor:
    """The exponential map se(2) → SE(2).

    Args:
        tangent: (..., 3) tangent vectors `(v_x, v_y, ω)` (metres, metres, radians).

    Returns:
        (..., 3) poses `(V(ω) · v, wrap(ω))` with `V = [[A, -B], [B, A]]`, `A = sin ω / ω`,
        `B = (1 - cos ω) / ω` (Taylor series near ω = 0).
    """
    _check_pose("tangent", tangent)
    vx, vy, omega = tangent[..., 0], tangent[..., 1], tangent[..., 2]
    a, b = _v_coefficients(omega)
    x = a * vx - b * vy
    y = b * vx + a * vy
    return torch.stack([x, y, wrap_angle(omega)], dim=-1)


def log(pose: Tensor) -> Tensor:
    """The logarithm SE(2) → se(2), the inverse of `exp` for `|ω| < π`.

    Args:
        pose: (..., 3) poses; the heading is wrapped first, so `ω ∈ [-π, π)`.

    Returns:
        (..., 3) tangent vectors `(V(ω)⁻¹ · t, ω)`, with
        `V⁻¹ = [[h, ω/2], [-ω/2, h]]`, `h = (ω/2) · cot(ω/2)` (Taylor series near ω = 0).
    """
    _check_pose("pose", pose)
    omega = wrap_angle(pose[..., 2])
    half = 0.5 * omega
    small = omega.abs() < _small_angle_threshold(omega.dtype)
    half_safe = torch.where(small, torch.ones_like(half), half)
    h_exact = half_safe * torch.cos(half_safe) / torch.sin(half_safe)
    w2 = omega * omega
    h_taylor = 1.0 - w2 / 12.0 - w2 * w2 / 720.0
    h = torch.where(small, h_taylor, h_exact)
    x, y = pose[..., 0], pose[..., 1]
    vx = h * x + half * y
    vy = -half * x + h * y
    return torch.stack([vx, vy, omega], dim=-1)


def transform_points(pose: Tensor, points: Tensor) -> Tensor:
    """Maps 2-D points from a pose's frame into its parent frame.

    Args:
        pose: (..., 3) poses `T_a_b`.
        points: (..., M, 2) points `p_b` (metres); the leading dims broadcast against `pose`'s.

    Returns:
        (..., M, 2) points `p_a = R(θ) p_b + t`.
    """
    _check_pose("pose", pose)
    if points.ndim < 2 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., M, 2), got {tuple(points.shape)}")
    cos_t = torch.cos(pose[..., 2])[..., None]  # (..., 1): one rotation per pose, shared by its M points
    sin_t = torch.sin(pose[..., 2])[..., None]
    px, py = points[..., 0], points[..., 1]
    x = cos_t * px - sin_t * py + pose[..., 0, None]
    y = sin_t * px + cos_t * py + pose[..., 1, None]
    return torch.stack([x, y], dim=-1)


def interpolate(a: Tensor, b: Tensor, t: Tensor | float) -> Tensor:
    """Geodesic interpolation `a ⊕ exp(t · log(a⁻¹ ⊕ b))`.

    Args:
        a: (..., 3) poses at t = 0.
        b: (..., 3) poses at t = 1.
        t: (...) or scalar interpolation parameter (0: `a`, 1: `b`; values outside [0, 1] extrapolate
            along the same constant-curvature arc).

    Returns:
        (..., 3) poses. The arc turns the short way round (`|Δθ| ≤ π`).
    """
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    xi = log(relative(a, b))
    return compose(a, exp(t[..., None] * xi))


def matrix3_from_se2(pose: Tensor) -> Tensor:
    """Homogeneous 3×3 matrices of poses.

    Args:
        pose: (..., 3) poses.

    Returns:
        (..., 3, 3) `[[cos θ, -sin θ, x], [sin θ, cos θ, y], [0, 0, 1]]`.
    """
    _check_pose("pose", pose)
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rows = [
        torch.stack([c, -s, pose[..., 0]], dim=-1),
        torch.stack([s, c, pose[..., 1]], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def se2_from_matrix3(matrix: Tensor) -> Tensor:
    """Poses from homogeneous 3×3 matrices (the heading is `atan2(R₁₀, R₀₀)`).

    Args:
        matrix: (..., 3, 3) homogeneous SE(2) matrices.

    Returns:
        (..., 3) poses.
    """
    if matrix.ndim < 2 or matrix.shape[-2:] != (3, 3):
        raise ValueError(f"matrix must have shape (..., 3, 3), got {tuple(matrix.shape)}")
    theta = torch.atan2(matrix[..., 1, 0], matrix[..., 0, 0])
    return torch.stack([matrix[..., 0, 2], matrix[..., 1, 2], wrap_angle(theta)], dim=-1)
