"""SE(3) → SE(2): yaw from quaternions and 4×4 matrices, planar poses as 4×4, 3-D transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bevpf_core.geometry import se2, se3

F64 = torch.float64


def test_yaw_from_quaternion_matches_scipy_zyx_yaw():
    rng = np.random.default_rng(0)
    # Keep |pitch| < 80°, where yaw is well defined.
    euler = np.stack(
        [rng.uniform(-np.pi, np.pi, 500), rng.uniform(-1.4, 1.4, 500), rng.uniform(-np.pi, np.pi, 500)], axis=1
    )
    rot = Rotation.from_euler("ZYX", euler)
    q = torch.from_numpy(rot.as_quat())  # scipy: (x, y, z, w)
    yaw = se3.yaw_from_quaternion(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    err = se2.wrap_angle(yaw - torch.from_numpy(euler[:, 0]))
    assert float(err.abs().max()) < 1e-9
    # The sign of a quaternion and its norm do not matter.
    yaw_neg = se3.yaw_from_quaternion(-3 * q[:, 0], -3 * q[:, 1], -3 * q[:, 2], -3 * q[:, 3])
    assert float(se2.wrap_angle(yaw_neg - yaw).abs().max()) < 1e-9
    # Same yaw as the rotation matrix.
    T = torch.eye(4, dtype=F64).repeat(500, 1, 1)
    T[:, :3, :3] = torch.from_numpy(rot.as_matrix())
    assert float(se2.wrap_angle(se3.se2_from_matrix4(T)[:, 2] - yaw).abs().max()) < 1e-9


def test_yaw_from_quaternion_is_xyzw_order():
    half = 0.5 * 0.9
    yaw = se3.yaw_from_quaternion(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(math.sin(half)),
                                  torch.tensor(math.cos(half)))
    assert float(yaw) == pytest.approx(0.9, abs=1e-6)
    # Broadcasts its arguments.
    out = se3.yaw_from_quaternion(torch.zeros(4, 1), torch.zeros(1, 3), torch.zeros(()), torch.ones(4, 3))
    assert out.shape == (4, 3)


def test_matrix4_round_trip_and_translation():
    g = torch.Generator().manual_seed(0)
    poses = torch.cat([torch.randn(20, 2, generator=g, dtype=F64) * 100,
                       (torch.rand(20, 1, generator=g, dtype=F64) * 2 - 1) * math.pi], dim=1)
    T = se3.matrix4_from_se2(poses, z=1.5)
    assert T.shape == (20, 4, 4)
    torch.testing.assert_close(T[:, 2, 3], torch.full((20,), 1.5, dtype=F64))
    torch.testing.assert_close(T[:, :3, :3] @ T[:, :3, :3].transpose(1, 2), torch.eye(3, dtype=F64).expand(20, 3, 3))
    back = se3.se2_from_matrix4(T)
    torch.testing.assert_close(back[:, :2], poses[:, :2])
    assert float(se2.wrap_angle(back[:, 2] - poses[:, 2]).abs().max()) < 1e-12
    # Composition agrees with the 4×4 product.
    a, b = poses[:10], poses[10:]
    prod = se3.se2_from_matrix4(se3.matrix4_from_se2(a) @ se3.matrix4_from_se2(b))
    torch.testing.assert_close(prod[:, :2], se2.compose(a, b)[:, :2])


def test_se2_from_matrix4_drops_roll_pitch_and_z():
    rot = Rotation.from_euler("ZYX", [0.7, 0.2, -0.3])
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = torch.from_numpy(rot.as_matrix())
    T[:3, 3] = torch.tensor([4.0, -2.0, 9.0], dtype=F64)
    torch.testing.assert_close(se3.se2_from_matrix4(T), torch.tensor([4.0, -2.0, 0.7], dtype=F64))


def test_transform_points3_single_and_batched():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(6, 5, 3, generator=g, dtype=F64)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = torch.from_numpy(Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix())
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    out = se3.transform_points3(T, pts)
    homog = torch.cat([pts, torch.ones(6, 5, 1, dtype=F64)], dim=-1)
    torch.testing.assert_close(out, (homog @ T.T)[..., :3])
    batched = se3.transform_points3(T.expand(6, 1, 4, 4), pts)
    torch.testing.assert_close(batched, out)
    with pytest.raises(ValueError, match="T_a_b"):
        se3.transform_points3(torch.eye(3), pts)
