"""SE(2): group laws, exp/log, broadcasting, gradients, wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bevpf_core.geometry import se2

F64 = torch.float64
coord = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False, allow_infinity=False, exclude_max=True)
pose = st.tuples(coord, coord, angle).map(lambda p: torch.tensor(p, dtype=F64))
# Tangents with |ω| < π, where log ∘ exp is the identity.
tangent = st.tuples(
    st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.1, 3.1, allow_nan=False)
).map(lambda p: torch.tensor(p, dtype=F64))


def angle_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return se2.wrap_angle(a - b).abs()


def assert_pose_close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-9) -> None:
    torch.testing.assert_close(a[..., :2], b[..., :2], atol=atol, rtol=0)
    assert float(angle_diff(a[..., 2], b[..., 2]).max()) <= atol


def random_poses(shape: tuple[int, ...], seed: int = 0, dtype=F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = 20 * torch.randn(*shape, 2, generator=g, dtype=dtype)
    theta = (torch.rand(*shape, 1, generator=g, dtype=dtype) * 2 - 1) * math.pi
    return torch.cat([xy, theta], dim=-1)


@settings(max_examples=200, deadline=None)
@given(pose, pose, pose)
def test_compose_is_associative(a, b, c):
    assert_pose_close(se2.compose(se2.compose(a, b), c), se2.compose(a, se2.compose(b, c)), atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(pose)
def test_identity_and_inverse(a):
    e = se2.identity(dtype=F64)
    assert_pose_close(se2.compose(a, e), a)
    assert_pose_close(se2.compose(e, a), a)
    assert_pose_close(se2.compose(se2.inverse(a), a), e, atol=1e-9)
    assert_pose_close(se2.compose(a, se2.inverse(a)), e, atol=1e-9)
    assert_pose_close(se2.inverse(se2.inverse(a)), a)


@settings(max_examples=200, deadline=None)
@given(pose, pose)
def test_relative_is_inverse_then_compose(a, b):
    assert_pose_close(se2.relative(a, b), se2.compose(se2.inverse(a), b), atol=1e-9)
    assert_pose_close(se2.compose(a, se2.relative(a, b)), b, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(pose)
def test_exp_of_log_is_identity(a):
    assert_pose_close(se2.exp(se2.log(a)), a, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(tangent)
def test_log_of_exp_is_identity(xi):
    torch.testing.assert_close(se2.log(se2.exp(xi)), xi, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("omega", [0.0, 1e-9, -1e-6, 1e-4, 0.0187, 0.5, -3.0])
def test_exp_matches_matrix_exponential(omega):
    xi = torch.tensor([1.3, -0.7, omega], dtype=F64)
    hat = torch.tensor([[0.0, -omega, 1.3], [omega, 0.0, -0.7], [0.0, 0.0, 0.0]], dtype=F64)
    expected = se2.se2_from_matrix3(torch.linalg.matrix_exp(hat))
    assert_pose_close(se2.exp(xi), expected, atol=1e-12)


def test_exp_is_an_arc_of_constant_curvature():
    # Driving 10 m on a circle of radius 20 m: the chord ends on that circle.
    arc = se2.exp(torch.tensor([10.0, 0.0, 0.5], dtype=F64))
    centre = torch.tensor([0.0, 20.0], dtype=F64)
    assert float(torch.linalg.vector_norm(arc[:2] - centre)) == pytest.approx(20.0, abs=1e-12)


@pytest.mark.parametrize("omega", [0.0, 1e-7, -2e-4, 0.3, 2.5])
def test_small_angle_exp_float32_matches_float64(omega):
    xi = torch.tensor([2.0, 0.5, omega], dtype=F64)
    torch.testing.assert_close(se2.exp(xi.float()).double(), se2.exp(xi), atol=2e-6, rtol=0)
    torch.testing.assert_close(se2.log(se2.exp(xi).float()).double(), xi, atol=2e-6, rtol=0)


def test_broadcasting_shapes():
    a = random_poses((4, 1, 5), seed=1)
    b = random_poses((3, 1), seed=2)
    assert se2.compose(a, b).shape == (4, 3, 5, 3)
    assert se2.relative(a, b).shape == (4, 3, 5, 3)
    assert se2.inverse(a).shape == a.shape
    assert se2.exp(a).shape == se2.log(a).shape == a.shape
    points = torch.randn(7, 2, dtype=F64)
    assert se2.transform_points(a, points).shape == (4, 1, 5, 7, 2)
    assert se2.interpolate(a, b, torch.rand(5, dtype=F64)).shape == (4, 3, 5, 3)
    assert se2.matrix3_from_se2(a).shape == (4, 1, 5, 3, 3)
    # Broadcast results agree with the element-wise ones.
    ab = se2.compose(a, b)
    assert_pose_close(ab[2, 1, 3], se2.compose(a[2, 0, 3], b[1, 0]))


def test_keeps_dtype_and_device():
    for dtype in (torch.float32, F64):
        a = random_poses((5,), dtype=dtype)
        for out in (se2.compose(a, a), se2.inverse(a), se2.exp(a), se2.log(a), se2.wrap_angle(a[:, 2])):
            assert out.dtype == dtype and out.device == a.device


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        se2.compose(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="points"):
        se2.transform_points(torch.zeros(3), torch.zeros(5, 3))


@settings(max_examples=100, deadline=None)
@given(pose, pose, st.lists(st.tuples(coord, coord), min_size=1, max_size=5))
def test_transform_points_is_a_group_action(a, b, pts):
    p = torch.tensor(pts, dtype=F64)
    lhs = se2.transform_points(se2.compose(a, b), p)
    rhs = se2.transform_points(a, se2.transform_points(b, p))
    torch.testing.assert_close(lhs, rhs, atol=1e-8, rtol=0)
    # Same as the homogeneous matrix product.
    homog = torch.cat([p, torch.ones(len(pts), 1, dtype=F64)], dim=1)
    torch.testing.assert_close(lhs, (homog @ se2.matrix3_from_se2(se2.compose(a, b)).T)[:, :2], atol=1e-8, rtol=0)


@settings(max_examples=100, deadline=None)
@given(pose)
def test_matrix3_round_trip(a):
    assert_pose_close(se2.se2_from_matrix3(se2.matrix3_from_se2(a)), a, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(pose, pose, st.floats(0.0, 1.0))
def test_interpolate_endpoints_and_midpoint(a, b, t):
    assert_pose_close(se2.interpolate(a, b, 0.0), a, atol=1e-9)
    assert_pose_close(se2.interpolate(a, b, 1.0), b, atol=1e-7)
    # Moving the fraction t from a, then the rest from there, reaches b.
    mid = se2.interpolate(a, b, t)
    assert_pose_close(se2.interpolate(mid, b, 1.0), b, atol=1e-7)
    # The geodesic splits the tangent linearly.
    xi = se2.log(se2.relative(a, b))
    torch.testing.assert_close(se2.log(se2.relative(a, mid)), t * xi, atol=1e-7, rtol=1e-7)


def test_interpolate_takes_the_short_way_round():
    a = torch.tensor([0.0, 0.0, math.pi - 0.1], dtype=F64)
    b = torch.tensor([0.0, 0.0, -math.pi + 0.1], dtype=F64)
    mid = se2.interpolate(a, b, 0.5)
    assert float(angle_diff(mid[2], torch.tensor(math.pi, dtype=F64))) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_wrap_angle_range(dtype):
    pi = torch.tensor(math.pi, dtype=dtype)
    raw = torch.cat(
        [
            torch.linspace(-50, 50, 10001, dtype=dtype),
            torch.tensor([-math.pi, math.pi, 3 * math.pi, -3 * math.pi, -1e-30, 1e-30, 0.0], dtype=dtype),
            torch.nextafter(pi, torch.tensor(0.0, dtype=dtype))[None],
            -pi[None],
        ]
    )
    wrapped = se2.wrap_angle(raw)
    assert bool((wrapped >= -pi).all()) and bool((wrapped < pi).all())
    # Same angle: the difference is a multiple of 2π.
    k = (raw.double() - wrapped.double()) / (2 * math.pi)
    tol = 1e-12 if dtype == F64 else 1e-5 * (1 + raw.abs().double().max())
    assert float((k - k.round()).abs().max()) < tol
    assert float(se2.wrap_angle(torch.tensor(math.pi, dtype=dtype))) == pytest.approx(-math.pi)


def test_gradcheck_compose_inverse_relative():
    a = random_poses((6,), seed=3).requires_grad_()
    b = random_poses((6,), seed=4).requires_grad_()
    assert torch.autograd.gradcheck(se2.compose, (a, b))
    assert torch.autograd.gradcheck(se2.inverse, (a,))
    assert torch.autograd.gradcheck(se2.relative, (a, b))


@pytest.mark.parametrize("omega", [0.0, 1e-8, -1e-5, 1.2e-4, 1e-3, 0.7, -2.9])
def test_gradcheck_exp_log_near_and_away_from_zero(omega):
    xi = torch.tensor([[1.5, -0.4, omega], [-3.0, 2.0, omega]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(se2.exp, (xi,))
    assert torch.autograd.gradcheck(se2.log, (xi,))


def test_gradients_are_finite_at_exactly_zero():
    xi = torch.zeros(3, dtype=torch.float32, requires_grad=True)
    (se2.exp(xi).sum() + se2.log(xi).sum()).backward()
    assert bool(torch.isfinite(xi.grad).all())


def test_numpy_reference_compose():
    a = random_poses((50,), seed=5)
    b = random_poses((50,), seed=6)
    an, bn = a.numpy(), b.numpy()
    out = np.empty_like(an)
    for i in range(len(an)):
        c, s = np.cos(an[i, 2]), np.sin(an[i, 2])
        out[i, :2] = an[i, :2] + np.array([[c, -s], [s, c]]) @ bn[i, :2]
        out[i, 2] = an[i, 2] + bn[i, 2]
    assert_pose_close(se2.compose(a, b), torch.from_numpy(out), atol=1e-10)
