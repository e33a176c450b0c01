"""Lift-Splat: the scatter softmax, and where lifted points land in the BEV grid (the conventions)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from bevpf_core.networks.bev_grid import bev_cell_centres, robot_to_bev_index
from bevpf_core.networks.bev_mapper import BevMapper, lift_feature_pixels, splat_softmax

# Optical axes (columns: x right, y down, z forward) of a forward camera in the robot frame.
R_ROBOT_FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_extrinsic(height_m: float, pitch_down_rad: float) -> np.ndarray:
    """T_robot_camera of a forward camera `height_m` above the robot origin, pitched down."""
    c, s = math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # rotation about robot y (left): nose down
    T = np.eye(4)
    T[:3, :3] = pitch @ R_ROBOT_FORWARD_CAMERA
    T[:3, 3] = (0.0, 0.0, height_m)
    return T


def test_extrinsic_helper_points_the_optical_axis_forward_and_down():
    T = camera_extrinsic(1.5, math.radians(10.0))
    np.testing.assert_allclose(T[:3, 2], [math.cos(math.radians(10)), 0.0, -math.sin(math.radians(10))], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image right = robot right (−y)


def test_splat_softmax_is_the_per_cell_softmax_weighted_mean(device):
    gen = torch.Generator().manual_seed(0)
    batch, points, channels, cells = 2, 300, 3, 12
    values = torch.randn(batch, points, channels, generator=gen)
    logits = 3.0 * torch.randn(batch, points, generator=gen)
    logits[0, :5] = 1000.0  # large logits must not overflow
    cell = torch.randint(-1, cells, (batch, points), generator=gen)
    cell[:, -1] = 7  # cell 7 is occupied; cell 11 is left empty
    cell[cell == 11] = -1
    averaged, occupied = (t.cpu() for t in splat_softmax(values.to(device), logits.to(device), cell.to(device), cells))
    assert torch.isfinite(averaged).all()
    for b in range(batch):
        for k in range(cells):
            members = cell[b] == k
            assert occupied[b, k] == members.any()
            if members.any():
                w = torch.softmax(logits[b, members], dim=0)
                torch.testing.assert_close(averaged[b, k], (w[:, None] * values[b, members]).sum(0))
            else:
                assert (averaged[b, k] == 0).all()


def test_splat_softmax_passes_gradients_to_values_and_logits():
    gen = torch.Generator().manual_seed(1)
    values = torch.randn(1, 50, 2, generator=gen, requires_grad=True)
    logits = torch.randn(1, 50, generator=gen, requires_grad=True)
    cell = torch.randint(0, 4, (1, 50), generator=gen)
    target = torch.randn(1, 4, 2, generator=gen)
    (splat_softmax(values, logits, cell, 4)[0] - target).square().sum().backward()
    assert values.grad.abs().sum() > 0 and logits.grad.abs().sum() > 0


def test_robot_to_bev_index_rounds_to_the_nearest_cell_centre():
    res = 0.5
    centres = bev_cell_centres(8, 6, res)
    row, col, inside = robot_to_bev_index(centres + 0.24 * res, 8, 6, res)
    assert inside.all()
    assert torch.equal(row, torch.arange(8)[:, None].expand(8, 6))
    assert torch.equal(col, torch.arange(6)[None, :].expand(8, 6))
    assert centres[7, 3].tolist() == [0.0, 0.0]  # the robot: bottom row, column W_b // 2
    # W_b = 6: columns 0…5 span y ∈ (−1.25, 1.75]; rows span x ∈ [−0.25, 3.75).
    probes = torch.tensor([[-0.3, 0.0], [0.0, 1.8], [0.0, -1.3], [3.76, 0.0], [3.7, 1.7], [-0.2, -1.2]])
    _, _, inside = robot_to_bev_index(probes, 8, 6, res)
    assert inside.tolist() == [False, False, False, False, True, True]


# --- (b) flat ground seen by a camera 1.5 m high, pitched down 10° -----------------------------------

CAM_HEIGHT_M = 1.5
PITCH_RAD = math.radians(10.0)
FEAT_HW = (24, 32)  # the feature grid; the depth image is rendered at this resolution
IMAGE_HW = (96, 128)  # the image K belongs to: stride 4
STRAIGHT_AHEAD_FEATURE = (16, 16)  # (row, col) of the feature pixel that sees the ground 10 m ahead
AHEAD_M = 10.0
RES = 0.25
BEV = 96


def flat_ground_setup():
    """K, T_robot_camera, a depth image of the plane z = 0 (at feature resolution) and the analytic
    robot-frame ground point of every feature pixel (NaN where the ray misses the ground)."""
    fx = fy = 60.0
    # Image coordinates of feature-pixel centres (integer-centred pixels, stride 4): (j + ½)·4 − ½.
    u = (np.arange(FEAT_HW[1]) + 0.5) * 4 - 0.5
    v = (np.arange(FEAT_HW[0]) + 0.5) * 4 - 0.5
    i0, j0 = STRAIGHT_AHEAD_FEATURE
    cx = u[j0]  # that column looks straight ahead ...
    below_axis = math.atan2(CAM_HEIGHT_M, AHEAD_M) - PITCH_RAD  # ... and that row at the ground 10 m away
    cy = v[i0] - fy * math.tan(below_axis)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    T = camera_extrinsic(CAM_HEIGHT_M, PITCH_RAD)
    uu, vv = np.meshgrid(u, v)
    rays_cam = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], axis=-1)  # z = 1
    rays_robot = rays_cam @ T[:3, :3].T
    hits = rays_robot[..., 2] < -1e-9
    depth = np.where(hits, -CAM_HEIGHT_M / np.where(hits, rays_robot[..., 2], -1.0), 0.0)  # z-depth
    ground = T[:3, 3] + depth[..., None] * rays_robot
    ground[~hits] = np.nan
    return K, T, depth, ground, uu - cx


def test_flat_ground_lifts_onto_the_plane_and_straight_ahead():
    K, T, depth, ground, _ = flat_ground_setup()
    points, depth_f, valid = lift_feature_pixels(
        torch.tensor(depth[None], dtype=torch.float32),
        torch.tensor(K[None]),
        torch.tensor(T[None]),
        FEAT_HW,
        IMAGE_HW,
        max_depth_m=100.0,
    )
    points = points[0].reshape(*FEAT_HW, 3).double().numpy()
    valid = valid[0].reshape(FEAT_HW).numpy()
    hits = np.isfinite(ground[..., 0]) & (depth <= 100.0) & (depth >= 0.1)
    assert np.array_equal(valid, hits) and valid.sum() > 200
    error = np.abs(points[valid] - ground[valid]).max(axis=1)
    assert (error <= 1e-5 * depth[valid] + 1e-4).all(), error.max()  # float32 of the library
    assert (np.abs(points[valid][:, 2]) <= 1e-5 * depth[valid] + 1e-4).all()
    np.testing.assert_allclose(points[STRAIGHT_AHEAD_FEATURE], [AHEAD_M, 0.0, 0.0], atol=1e-4)


def test_flat_ground_splats_into_the_expected_cells(seeded):
    """Point 10 m straight ahead → centre column, row H_b − 1 − 10/res; points right of the image
    centre → columns right of W_b // 2; every cell averages only points inside it."""
    K, T, depth, ground, du = flat_ground_setup()
    channels = 4
    # Features carry what the test knows independently: the analytic ground point and the image side.
    feat = np.zeros((channels, *FEAT_HW))
    feat[0], feat[1] = np.nan_to_num(ground[..., 0]), np.nan_to_num(ground[..., 1])
    feat[2] = np.sign(du)
    feat[3] = 1.0
    mapper = BevMapper(channels, bev_hw=(BEV, BEV), max_depth_m=100.0)
    bev, valid = mapper(
        torch.tensor(feat[None], dtype=torch.float32),
        torch.tensor(depth[None], dtype=torch.float32),
        torch.tensor(K[None]),
        torch.tensor(T[None]),
        torch.tensor([RES]),
        image_hw=IMAGE_HW,
    )
    bev, valid = bev[0].detach().double(), valid[0, 0]
    assert bev.shape == (channels, BEV, BEV) and valid.dtype == torch.bool
    row_ahead, centre = BEV - 1 - round(AHEAD_M / RES), BEV // 2
    assert valid[row_ahead, centre]
    torch.testing.assert_close(
        bev[:2, row_ahead, centre], torch.tensor([AHEAD_M, 0.0], dtype=torch.float64), atol=0.13, rtol=0
    )
    # Each valid cell holds a convex combination of its own points: its mean lies inside the cell.
    centres = bev_cell_centres(BEV, BEV, RES, dtype=torch.float64).permute(2, 0, 1)  # (2, H_b, W_b)
    assert ((bev[:2] - centres).abs()[:, valid] <= RES / 2 + 1e-4).all()
    assert (bev[:, ~valid] == 0).all()
    cols = torch.arange(BEV)[None, :].expand(BEV, BEV)
    right, left = valid & (cols > centre), valid & (cols < centre)
    assert right.sum() > 20 and left.sum() > 20
    assert (bev[2][right] == 1).all() and (bev[2][left] == -1).all()
    # Nothing lands behind the first ground point (~2 m ahead of the robot) and nothing beyond the grid.
    first_ground_row = BEV - 1 - math.floor(np.nanmin(ground[..., 0]) / RES + 0.5)
    assert not valid[first_ground_row + 1 :].any()


def test_batched_mapping_equals_one_frame_at_a_time(seeded):
    K, T, depth, _, _ = flat_ground_setup()
    gen = torch.Generator().manual_seed(2)
    feats = torch.randn(2, 8, *FEAT_HW, generator=gen)
    depths = torch.tensor(np.stack([depth, 0.7 * depth]), dtype=torch.float32)
    Ks, Ts = torch.tensor(np.stack([K, K])), torch.tensor(np.stack([T, camera_extrinsic(1.0, 0.0)]))
    res = torch.tensor([RES, 0.4])
    mapper = BevMapper(8, bev_hw=(BEV, BEV))
    bev, valid = mapper(feats, depths, Ks, Ts, res, image_hw=IMAGE_HW)
    for b in range(2):
        one, one_valid = mapper(
            feats[b : b + 1], depths[b : b + 1], Ks[b : b + 1], Ts[b : b + 1], res[b : b + 1], IMAGE_HW
        )
        torch.testing.assert_close(bev[b : b + 1], one)
        assert torch.equal(valid[b : b + 1], one_valid)
    assert not torch.equal(valid[0], valid[1])


# --- (c) a real depth frame ---------------------------------------------------------------------------


def test_real_open3d_depth_frame_gives_a_sane_footprint(real_data_dir, seeded):
    """Open3D's RGB-D test frame (isl-org/Open3D, examples/test_data/RGBD, MIT): uint16 mm, 640 × 480,
    PrimeSense default intrinsics, mounted as a forward camera 1 m above the robot origin."""
    raw = cv2.imread(str(real_data_dir / "open3d_rgbd" / "depth" / "00000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (480, 640)
    depth = torch.tensor(raw.astype(np.float32) / 1000.0)[None]
    K = torch.tensor([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])[None]
    T = torch.tensor(camera_extrinsic(1.0, 0.0))[None]
    feat_hw = (120, 160)  # stride 4
    points, depth_f, valid = lift_feature_pixels(depth, K, T, feat_hw, (480, 640))
    points, depth_f, valid = points[0], depth_f[0], valid[0]
    assert 0.8 * feat_hw[0] * feat_hw[1] < valid.sum() <= feat_hw[0] * feat_hw[1]  # ~87 % of pixels have depth
    p = points[valid]
    d_max = raw.max() / 1000.0
    assert (p[:, 0] > 0.5).all()  # in front of the camera (nearest surface ~1 m)
    assert (p[:, 0] <= d_max + 1e-3).all() and (p[:, :2].norm(dim=1) <= d_max * math.hypot(1, 320 / 525) + 1e-3).all()
    torch.testing.assert_close(p[:, 0], depth_f[valid])  # forward camera: robot x = optical depth
    half_fov = math.atan2(320.0, 525.0)
    assert (torch.atan2(p[:, 1], p[:, 0]).abs() <= half_fov + 1e-3).all()
    assert ((p[:, 2] > 1.0 - 1.6) & (p[:, 2] < 1.0 + 1.6)).all()  # within the vertical FOV at ≤ 2.7 m

    res, cells = 0.05, 128  # a 6.4 m × 6.4 m grid covers the room
    mapper = BevMapper(4, bev_hw=(cells, cells))
    feats = torch.randn(1, 4, *feat_hw, generator=torch.Generator().manual_seed(3))
    bev, bev_valid = mapper(feats, depth, K, T, torch.tensor([res]), image_hw=(480, 640))
    bev_valid = bev_valid[0, 0]
    assert torch.isfinite(bev).all()
    # Occupied cells: the footprint of surfaces 1–2.7 m away (811 measured), at most the whole FOV wedge.
    n_cells = int(bev_valid.sum())
    wedge_cells = d_max**2 * math.tan(half_fov) / res**2  # area of the triangle out to d_max, in cells
    assert 400 < n_cells < wedge_cells
    centres = bev_cell_centres(cells, cells, res)[bev_valid]
    assert (centres[:, 0] > 0.5 - res).all() and (centres[:, 0] < d_max + res).all()
    assert (torch.atan2(centres[:, 1], centres[:, 0]).abs() <= half_fov + 0.05).all()


# --- (d) the weight nets, and the one forward the ONNX export runs -------------------------------------


def test_conv3x3_weight_net_sees_neighbours_and_its_temperature(seeded):
    """The authors' weight net: a point's logit depends on its 3 × 3 neighbours far more than on the rest of the
    map (which reaches it only through GroupNorm's statistics), and is divided by exp(log_temperature)."""
    mapper = BevMapper(16, bev_hw=(8, 8), weight_net="conv3x3").eval()
    gen = torch.Generator().manual_seed(5)
    features, depth_in = torch.randn(1, 16, 12, 12, generator=gen), torch.rand(1, 1, 12, 12, generator=gen)
    with torch.no_grad():
        logits = mapper.point_logits(features, depth_in)
        moved = features.clone()
        moved[..., 5, 6] += 3.0
        change = (mapper.point_logits(moved, depth_in) - logits).abs()[0, 0]
        neighbours = change[4:7, 5:8].min()
        assert neighbours > 10 * change[0:3, 0:3].max()
        mapper.log_temperature.fill_(math.log(2.0))
        torch.testing.assert_close(mapper.point_logits(features, depth_in), logits / 2)
    with pytest.raises(ValueError, match="weight_net must be 'mlp' or 'conv3x3', got 'attention'"):
        BevMapper(16, bev_hw=(8, 8), weight_net="attention")


@pytest.mark.parametrize("weight_net", ["mlp", "conv3x3"])
def test_the_export_graph_runs_bev_mapper_forward(weight_net, tiny_model_config, seeded):
    """The ONNX graph module is `BevMapper.forward` with the export-safe splat: equal outputs (the export's
    image size is the config's square); the eager forward passes gradients to the features."""
    from bevpf_core.networks.export import onnx_graph_modules
    from bevpf_core.networks.model import build_model

    net = build_model(tiny_model_config(lift_weight_net=weight_net, lift_upsample=2)).eval()
    side = net.config.ground_image_px
    K = np.array([[side / 2, 0.0, side / 2 - 0.5], [0.0, side / 2, side / 2 - 0.5], [0.0, 0.0, 1.0]])
    T = camera_extrinsic(CAM_HEIGHT_M, PITCH_RAD)
    u, v = np.meshgrid(np.arange(side, dtype=np.float64), np.arange(side, dtype=np.float64))
    rays_z = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ T[2, :3]
    depth = np.where(rays_z < 0, -CAM_HEIGHT_M / np.minimum(rays_z, -1e-9), 0.0)  # flat ground, sky = 0
    stride = net.config.ground_feature_stride
    features = torch.randn(1, 16, side // stride, side // stride, generator=torch.Generator().manual_seed(6))
    features.requires_grad_(True)
    args = (
        features,
        torch.tensor(depth[None], dtype=torch.float32),
        torch.tensor(K[None], dtype=torch.float32),
        torch.tensor(T[None], dtype=torch.float32),
        torch.tensor([RES]),
    )
    bev, valid = net.bev_mapper(*args, image_hw=(side, side))
    with torch.no_grad():
        bev_graph, valid_graph = onnx_graph_modules(net)["bev_mapper"](*args)
    assert torch.equal(valid, valid_graph) and valid.sum() > 50
    torch.testing.assert_close(bev_graph, bev.detach(), rtol=0, atol=1e-6)
    bev.square().sum().backward()
    assert features.grad.abs().sum() > 0
