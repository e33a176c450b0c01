"""Pinhole camera: projection, back-projection, depth images, the move into the robot frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bevpf_core.geometry import camera

F64 = torch.float64
# The TartanDrive 2.0 rectified left camera (docs/data_contract.md §4), plus a little skew to exercise it.
K = torch.tensor([[477.605, 0.3, 499.5], [0.0, 477.605, 252.0], [0.0, 0.0, 1.0]], dtype=F64)
# Camera optical frame (z forward, x right, y down) → robot (x forward, y left, z up), camera 1.2 m up.
T_ROBOT_CAMERA = np.array(
    [[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.2], [0.0, 0.0, 0.0, 1.0]]
)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1000, 2000), st.floats(-500, 1000), st.floats(0.05, 200.0))
def test_backproject_then_project_is_identity(u, v, depth):
    uv = torch.tensor([u, v], dtype=F64)
    point = camera.backproject(uv, torch.tensor(depth, dtype=F64), K)
    uv2, depth2 = camera.project(point, K)
    torch.testing.assert_close(uv2, uv, atol=1e-8, rtol=0)
    assert float(depth2) == pytest.approx(depth, rel=1e-12)


def test_project_then_backproject_is_identity():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(100, 3, generator=g, dtype=F64) * torch.tensor([5.0, 2.0, 1.0], dtype=F64)
    pts[:, 2] = pts[:, 2].abs() + 0.5
    uv, depth = camera.project(pts, K)
    torch.testing.assert_close(camera.backproject(uv, depth, K), pts, atol=1e-10, rtol=0)


def test_principal_point_is_on_the_optical_axis():
    point = camera.backproject(torch.tensor([499.5, 252.0], dtype=F64), torch.tensor(7.0, dtype=F64), K)
    torch.testing.assert_close(point, torch.tensor([0.0, 0.0, 7.0], dtype=F64))
    # x right, y down: a pixel right of and below the centre is at +x, +y.
    point = camera.backproject(torch.tensor([600.0, 300.0], dtype=F64), torch.tensor(1.0, dtype=F64), K)
    assert float(point[0]) > 0 and float(point[1]) > 0


def test_project_behind_the_camera_stays_finite():
    uv, depth = camera.project(torch.tensor([[1.0, 1.0, -2.0], [0.0, 0.0, 0.0]], dtype=F64), K)
    assert bool(torch.isfinite(uv).all())
    assert depth.tolist() == [-2.0, 0.0]


def test_backproject_depth_image_matches_per_pixel_and_masks_invalid():
    g = torch.Generator().manual_seed(1)
    depth = torch.rand(6, 9, generator=g, dtype=F64) * 20 + 0.5
    depth[0, 0] = 0.0
    depth[1, 2] = float("nan")
    depth[2, 3] = float("inf")
    depth[3, 4] = -1.0
    pts = camera.backproject_depth_image(depth, K)
    assert pts.shape == (6, 9, 3)
    for r, c in [(0, 0), (1, 2), (2, 3), (3, 4)]:
        assert pts[r, c].tolist() == [0.0, 0.0, 0.0]
    r, c = 4, 7  # pixel (col 7, row 4) is centred at u = 7, v = 4
    expected = camera.backproject(torch.tensor([7.0, 4.0], dtype=F64), depth[r, c], K)
    torch.testing.assert_close(pts[r, c], expected)
    # Every valid pixel projects back onto its own integer coordinates.
    valid = depth > 0
    uv, z = camera.project(pts[valid & torch.isfinite(depth)], K)
    rows, cols = torch.nonzero(valid & torch.isfinite(depth), as_tuple=True)
    torch.testing.assert_close(uv, torch.stack([cols, rows], dim=1).to(F64), atol=1e-9, rtol=0)


def test_backproject_depth_image_batched_intrinsics():
    depth = torch.ones(2, 4, 5, dtype=torch.float32) * torch.tensor([2.0, 3.0]).view(2, 1, 1)
    Ks = torch.stack([K, K * torch.tensor([[2.0], [2.0], [1.0]], dtype=F64)]).float()
    pts = camera.backproject_depth_image(depth, Ks)
    assert pts.shape == (2, 4, 5, 3) and pts.dtype == torch.float32
    torch.testing.assert_close(pts[1], camera.backproject_depth_image(depth[1], Ks[1]))
    with pytest.raises(TypeError, match="floating"):
        camera.backproject_depth_image(torch.ones(4, 5, dtype=torch.int32), K)


def test_camera_to_robot_with_the_optical_frame_convention():
    ahead = torch.tensor([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0]], dtype=torch.float32)
    robot = camera.camera_to_robot(ahead, T_ROBOT_CAMERA)
    assert robot.dtype == torch.float32
    # 5 m along the optical axis = 5 m forward; camera-right = robot −y; camera-down = robot −z.
    torch.testing.assert_close(robot[0], torch.tensor([5.3, 0.0, 1.2]))
    torch.testing.assert_close(robot[1], torch.tensor([5.3, -1.0, 1.2]))
    torch.testing.assert_close(robot[2], torch.tensor([5.3, 0.0, 0.2]))
