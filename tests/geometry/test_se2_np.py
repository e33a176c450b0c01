"""The numpy SE(2) twin (bevpf_core.geometry.se2_np): the same wrap as se2.wrap_angle, the same group laws and
the same yaw of a quaternion as se3.yaw_from_quaternion."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bevpf_core.geometry import se2, se2_np, se3

PI = math.pi
# The awkward angles: ±π and their neighbours, multiples of π, tiny and huge magnitudes, signed zeros.
EDGES = np.array([
    PI, -PI, np.nextafter(PI, 0.0), np.nextafter(PI, 4.0), np.nextafter(-PI, 0.0), np.nextafter(-PI, -4.0),
    3 * PI, -3 * PI, 2 * PI, -2 * PI, 101 * PI, -101 * PI, 0.0, -0.0, 1e-30, -1e-30,
    1e6, -1e6, 1e9 + 0.5, 1e15, -1e15, 1e300, -1e300,
])


def _angles() -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.concatenate([
        EDGES,
        rng.normal(0.0, 1e-3, 2000),  # small angles: a shift by π would round these
        rng.uniform(-PI, PI, 2000),
        rng.uniform(-50.0, 50.0, 2000),
        rng.uniform(-1e9, 1e9, 2000),
        np.round(rng.uniform(-1e4, 1e4, 2000)) * PI,  # (near-)multiples of π, wrapping to about ±π
    ])


def test_numpy_and_torch_wraps_agree_bit_for_bit():
    angles = _angles()
    wrapped_np = se2_np.wrap_angle(angles)
    wrapped_torch = se2.wrap_angle(torch.from_numpy(angles)).numpy()
    assert wrapped_np.dtype == np.float64
    np.testing.assert_array_equal(wrapped_np, wrapped_torch)


def test_wrap_is_in_range_the_same_angle_and_idempotent():
    angles = _angles()
    wrapped = se2_np.wrap_angle(angles)
    assert np.all((wrapped >= -PI) & (wrapped < PI))
    moderate = np.abs(angles) < 1e6  # beyond, a float64 angle is only known to ~1e-10 of a turn
    turns = (angles[moderate] - wrapped[moderate]) / (2 * PI)
    np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(se2_np.wrap_angle(wrapped), wrapped)
    inside = (angles >= -PI) & (angles < PI)
    np.testing.assert_array_equal(wrapped[inside], angles[inside])  # in range: unchanged, bit for bit


def test_wrap_at_plus_and_minus_pi_and_odd_inputs():
    assert float(se2_np.wrap_angle(PI)) == -PI
    assert float(se2_np.wrap_angle(-PI)) == -PI
    assert float(se2_np.wrap_angle(3 * PI)) == -PI
    assert float(se2_np.wrap_angle(np.nextafter(-PI, -4.0))) == -PI  # mod rounds this up to 2π: -π, not +π
    assert se2_np.wrap_angle(0.5).shape == ()
    np.testing.assert_array_equal(se2_np.wrap_angle([1, 4]), [1.0, 4.0 - 2 * PI])
    assert np.isnan(se2_np.wrap_angle(np.nan))


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.normal(0.0, 300.0, (n, 2)), rng.uniform(-PI, PI, n)])


def _torch(fn, *poses: np.ndarray) -> np.ndarray:
    return fn(*(torch.from_numpy(p) for p in poses)).numpy()


def _assert_poses_close(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_allclose(a[..., :2], b[..., :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(se2_np.wrap_angle(a[..., 2] - b[..., 2]), 0.0, rtol=0, atol=1e-12)


def test_group_laws_match_the_torch_functions():
    a, b = _poses(500, 1), _poses(500, 2)
    _assert_poses_close(se2_np.compose(a, b), _torch(se2.compose, a, b))
    _assert_poses_close(se2_np.inverse(a), _torch(se2.inverse, a))
    _assert_poses_close(se2_np.relative(a, b), _torch(se2.relative, a, b))
    _assert_poses_close(se2_np.compose(se2_np.inverse(a), a), np.zeros_like(a))
    _assert_poses_close(se2_np.compose(a, se2_np.relative(a, b)), b)


def test_compose_is_the_matrix_product():
    a, b = _poses(1, 3)[0], _poses(1, 4)[0]

    def matrix(p):
        c, s = math.cos(p[2]), math.sin(p[2])
        return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])

    m = matrix(a) @ matrix(b)
    _assert_poses_close(se2_np.compose(a, b), np.array([m[0, 2], m[1, 2], math.atan2(m[1, 0], m[0, 0])]))


def test_broadcasting_float64_and_bad_shapes():
    a, b = _poses(4, 5), _poses(1, 6)[0]
    assert se2_np.compose(a, b).shape == (4, 3)
    assert se2_np.relative(b, a[:, None, :]).shape == (4, 1, 3)
    assert se2_np.inverse(a.astype(np.float32)).dtype == np.float64
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., 3\)"):
        se2_np.inverse(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="b must have shape"):
        se2_np.compose(a, 1.0)


# (x, y, z, w) quaternions where the yaw formula is delicate: identity, yaw ±π (signed zeros), yaw ±π/2, the x axis
# straight up or down (gimbal lock: num = den = 0), the zero quaternion, and far from unit norm.
H = math.sqrt(0.5)
QUATERNION_EDGES = np.array([
    [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, 0.0],
    [-0.0, 0.0, 1.0, -0.0], [0.0, 0.0, H, H], [0.0, 0.0, -H, H], [0.0, H, 0.0, H], [0.0, -H, 0.0, H],
    [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 3e-200, 1e-200],
    [0.0, 0.0, 7e150, -2e150], [0.5, -0.5, 0.5, 0.5],
])


def _yaw_np(q: np.ndarray) -> np.ndarray:
    return se2_np.yaw_from_quaternion(q[..., 0], q[..., 1], q[..., 2], q[..., 3])


def _yaw_torch(q: np.ndarray) -> np.ndarray:
    t = torch.from_numpy(q)
    return se3.yaw_from_quaternion(t[..., 0], t[..., 1], t[..., 2], t[..., 3]).numpy()


def test_numpy_and_torch_yaw_from_quaternion_agree_to_float64_precision():
    rng = np.random.default_rng(7)
    unit = Rotation.random(5000, random_state=8).as_quat()
    q = np.concatenate([
        unit,
        unit[:1000] * rng.uniform(1e-3, 1e3, (1000, 1)),  # unnormalised
        rng.normal(0.0, 1.0, (1000, 4)),                  # unnormalised, any direction
        -unit[:1000],                                     # the same rotations, negated
        QUATERNION_EDGES,
        -QUATERNION_EDGES,
    ])
    yaw_np, yaw_torch = _yaw_np(q), _yaw_torch(q)
    assert yaw_np.dtype == yaw_torch.dtype == np.float64
    assert np.all((yaw_np >= -PI) & (yaw_np < PI)) and np.all((yaw_torch >= -PI) & (yaw_torch < PI))
    # numpy's and torch's atan2 may differ in the last bit; the difference is taken around the circle.
    np.testing.assert_allclose(se2_np.wrap_angle(yaw_np - yaw_torch), 0.0, rtol=0, atol=np.spacing(PI))
    np.testing.assert_array_equal(_yaw_np(QUATERNION_EDGES), _yaw_torch(QUATERNION_EDGES))


def test_yaw_from_quaternion_edge_cases_sign_and_scale():
    assert float(se2_np.yaw_from_quaternion(0.0, 0.0, 0.0, 1.0)) == 0.0  # identity
    assert se2_np.yaw_from_quaternion(0.0, 0.0, 0.0, 1.0).shape == ()
    assert float(se2_np.yaw_from_quaternion(0.0, 0.0, 1.0, 0.0)) == -PI  # yaw π wraps to -π, as in se3
    assert float(se2_np.yaw_from_quaternion(0.0, 0.0, H, H)) == pytest.approx(PI / 2, abs=1e-15)
    q = Rotation.from_euler("ZYX", [2.5, 0.1, -0.2]).as_quat()
    assert float(se2_np.yaw_from_quaternion(*q)) == pytest.approx(2.5, abs=1e-12)
    assert float(se2_np.yaw_from_quaternion(*(3.0 * q))) == pytest.approx(2.5, abs=1e-12)
    unit = Rotation.random(500, random_state=9).as_quat()
    np.testing.assert_array_equal(_yaw_np(-unit), _yaw_np(unit))  # the sign cancels exactly in both terms
    np.testing.assert_array_equal(_yaw_np(-QUATERNION_EDGES), _yaw_np(QUATERNION_EDGES))
    assert se2_np.yaw_from_quaternion(np.zeros((4, 1)), np.zeros((1, 3)), 0.0, np.ones((4, 3))).shape == (4, 3)
