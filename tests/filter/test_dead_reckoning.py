"""Dead reckoning and odometry increments."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.filter import dead_reckoning, integrate_increments, odometry_increments
from bevpf_core.filter.dead_reckoning import dead_reckoning_utm
from bevpf_core.geometry import se2

F64 = torch.float64


def wiggly_path(t: int = 400, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xi = torch.stack([torch.rand(t, generator=g, dtype=F64) + 0.5, 0.05 * torch.randn(t, generator=g, dtype=F64),
                      0.2 * torch.randn(t, generator=g, dtype=F64)], dim=1)
    return integrate_increments(torch.tensor([3.0, -7.0, 2.9], dtype=F64), se2.exp(xi))


def test_integrate_increments_equals_sequential_composition():
    g = torch.Generator().manual_seed(1)
    inc = torch.randn(50, 3, generator=g, dtype=F64)
    x0 = torch.tensor([1.0, 2.0, -3.0], dtype=F64)
    out = integrate_increments(x0, inc)
    assert out.shape == (51, 3)
    pose = x0
    for k in range(50):
        pose = se2.compose(pose, inc[k])
        torch.testing.assert_close(out[k + 1, :2], pose[:2], atol=1e-10, rtol=0)
        assert float(se2.wrap_angle(out[k + 1, 2] - pose[2]).abs()) < 1e-10


def test_increments_then_integration_round_trip():
    odom = wiggly_path()
    inc = odometry_increments(odom)
    assert inc.shape == (400, 3)  # 401 poses
    rebuilt = integrate_increments(odom[0], inc)
    torch.testing.assert_close(rebuilt[:, :2], odom[:, :2], atol=1e-9, rtol=0)
    assert float(se2.wrap_angle(rebuilt[:, 2] - odom[:, 2]).abs().max()) < 1e-10


def test_dead_reckoning_undoes_a_rigid_odometry_frame_offset():
    T_map_robot = wiggly_path(seed=2)
    T_odom_map = torch.tensor([-120.0, 55.0, 1.1], dtype=F64)
    odom = se2.compose(T_odom_map, T_map_robot)  # perfect odometry in another frame
    dr = dead_reckoning(odom, T_map_robot[0])
    torch.testing.assert_close(dr[:, :2], T_map_robot[:, :2], atol=1e-9, rtol=0)
    assert float(se2.wrap_angle(dr[:, 2] - T_map_robot[:, 2]).abs().max()) < 1e-12


def test_dead_reckoning_accumulates_a_heading_error():
    # Straight 100 m in odometry, started 0.1 rad off: the end is ~10 m to the side.
    odom = torch.stack([torch.arange(101, dtype=F64), torch.zeros(101, dtype=F64), torch.zeros(101, dtype=F64)], 1)
    dr = dead_reckoning(odom, torch.tensor([0.0, 0.0, 0.1], dtype=F64))
    torch.testing.assert_close(dr[-1, :2], torch.tensor([100 * math.cos(0.1), 100 * math.sin(0.1)], dtype=F64))


def test_dead_reckoning_utm_recovers_a_utm_track_from_perfect_odometry():
    local = wiggly_path(seed=3)  # map-local track; in UTM it lies 10^5-10^6 m from the origin
    utm = local.numpy().copy()
    utm[:, :2] += [458_074.0, 5_429_380.0]
    odom = se2.compose(torch.tensor([-120.0, 55.0, 1.1], dtype=F64), local).numpy()  # another frame
    dr = dead_reckoning_utm(utm[0], odom[0], odom[1:])
    assert dr.shape == (400, 3) and dr.dtype == np.float64
    np.testing.assert_allclose(dr[:, :2], utm[1:, :2], rtol=0, atol=1e-8)
    assert float(se2.wrap_angle(torch.from_numpy(dr[:, 2] - utm[1:, 2])).abs().max()) < 1e-12
    assert np.all((dr[:, 2] >= -math.pi) & (dr[:, 2] < math.pi))


def test_dead_reckoning_utm_at_the_anchor_and_without_odometry():
    anchor_utm, anchor_odom = np.array([612_345.25, 4_101_234.75, -2.5]), np.array([7.0, -3.0, 0.4])
    np.testing.assert_array_equal(dead_reckoning_utm(anchor_utm, anchor_odom, anchor_odom[None]), anchor_utm[None])
    assert dead_reckoning_utm(anchor_utm, anchor_odom, np.zeros((0, 3))).shape == (0, 3)
    # Driving 10 m straight ahead in odometry moves 10 m along the anchor's UTM heading.
    ahead = se2.compose(torch.from_numpy(anchor_odom), torch.tensor([10.0, 0.0, 0.0], dtype=F64)).numpy()
    expected = anchor_utm[:2] + 10.0 * np.array([math.cos(-2.5), math.sin(-2.5)])
    np.testing.assert_allclose(dead_reckoning_utm(anchor_utm, anchor_odom, ahead[None])[0, :2], expected, atol=1e-9)


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="odom_poses"):
        odometry_increments(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="T_map_robot_0"):
        dead_reckoning(torch.zeros(5, 3), torch.zeros(2))
    with pytest.raises(ValueError, match="increments"):
        integrate_increments(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="anchor_utm"):
        dead_reckoning_utm(np.zeros(2), np.zeros(3), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="anchor_odom"):
        dead_reckoning_utm(np.zeros(3), np.zeros((1, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="odom_poses"):
        dead_reckoning_utm(np.zeros(3), np.zeros(3), np.zeros(3))
