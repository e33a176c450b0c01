"""The patch sampler pins the conventions: heading, forward, right, and the bottom-centre anchor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.networks.bev_grid import bev_cell_centres
from bevpf_core.networks.patch_sampler import feature_transform, patch_grid, sample_patches

# A north-up crop of 256 × 256 px at 0.25 m/px centred on the map-local origin; its feature map is
# 64 × 64 px at 1 m/px. Feature pixel (c, r) is centred at local (−32 + c + ½, 32 − r − ½).
CROP_RES = 0.25
T_LOCAL_CROP = torch.tensor([[CROP_RES, 0.0, -32.0], [0.0, -CROP_RES, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
FEAT = 64
BEV, RES = 96, 0.25  # BEV cells at the crop's resolution: 24 m × 24 m
PARTICLE_PX = (32, 32)  # (col, row) of the feature pixel the particle stands on: local (0.5, −0.5)


def local_of_feature_pixel(col: float, row: float) -> tuple[float, float]:
    return -32.0 + col + 0.5, 32.0 - row - 0.5


def test_feature_transform_scales_the_crop_transform():
    T_feat = feature_transform(T_LOCAL_CROP, 4)
    for c, r in [(0.0, 0.0), (0.5, 0.5), (10.25, 3.0)]:
        crop = T_LOCAL_CROP @ torch.tensor([4 * c, 4 * r, 1.0], dtype=torch.float64)
        torch.testing.assert_close(T_feat @ torch.tensor([c, r, 1.0], dtype=torch.float64), crop)
    x, y = (T_feat @ torch.tensor([32.5, 32.5, 1.0], dtype=torch.float64))[:2].tolist()
    assert (x, y) == local_of_feature_pixel(32, 32)


def _marker_patch(heading_rad: float, marker_offset_m: tuple[int, int]) -> torch.Tensor:
    """Sample the BEV patch of a particle on PARTICLE_PX facing `heading_rad` over a one-pixel marker
    placed `marker_offset_m` = (east, north) metres from it."""
    F = torch.zeros(1, 1, FEAT, FEAT)
    east, north = marker_offset_m
    F[0, 0, PARTICLE_PX[1] - north, PARTICLE_PX[0] + east] = 1.0
    x, y = local_of_feature_pixel(*PARTICLE_PX)
    pose = torch.tensor([[[x, y, heading_rad]]])
    return sample_patches(F, pose, feature_transform(T_LOCAL_CROP)[None], (BEV, BEV), torch.tensor([RES]))[0, 0, 0]


BOTTOM, CENTRE = BEV - 1, BEV // 2
TEN_M = round(10 / RES)


@pytest.mark.parametrize(
    ("heading_rad", "marker_offset_m", "expected_cell"),
    [
        pytest.param(math.pi / 2, (0, 10), (BOTTOM - TEN_M, CENTRE), id="facing-north-marker-ahead"),
        pytest.param(0.0, (0, 10), (BOTTOM, CENTRE - TEN_M), id="facing-east-north-is-left"),
        pytest.param(math.pi, (0, 10), (BOTTOM, CENTRE + TEN_M), id="facing-west-north-is-right"),
        pytest.param(math.pi / 2, (5, 0), (BOTTOM, CENTRE + round(5 / RES)), id="facing-north-east-is-right"),
        pytest.param(math.atan2(8, 6), (6, 8), (BOTTOM - TEN_M, CENTRE), id="oblique-heading-marker-ahead"),
        pytest.param(math.pi / 2, (0, 0), (BOTTOM, CENTRE), id="anchor-bottom-centre"),
        pytest.param(-2.0, (0, 0), (BOTTOM, CENTRE), id="anchor-any-heading"),
    ],
)
def test_marker_appears_where_the_conventions_say(heading_rad, marker_offset_m, expected_cell):
    patch = _marker_patch(heading_rad, marker_offset_m)
    peak = divmod(int(patch.argmax()), BEV)
    assert peak == expected_cell
    assert patch[expected_cell] == pytest.approx(1.0, abs=1e-5)  # sampled exactly at the pixel centre
    # The bilinear footprint of a 1 m feature pixel is a ±1 m square around the marker (rotated by the
    # heading): zero beyond √2 m ≈ 5.7 cells of the peak.
    r, c = expected_cell
    far = torch.ones_like(patch, dtype=torch.bool)
    far[max(r - 5, 0) : r + 6, max(c - 5, 0) : c + 6] = False
    assert patch[far].abs().max() < 1e-6


def test_marker_behind_the_particle_is_not_seen():
    assert _marker_patch(-math.pi / 2, (0, 10)).abs().max() == 0  # facing south, marker 10 m north


def test_linear_field_is_reproduced_for_any_pose(device):
    """F holds each feature pixel's own local (x, y): bilinear sampling reproduces it exactly, so the
    sampled patch must equal the ground point of every BEV cell for arbitrary poses, in a batch of two
    crops with different transforms."""
    gen = torch.Generator().manual_seed(0)
    bev, res = 32, torch.tensor([0.25, 0.4])  # 8 m / 12.8 m footprints
    T_crops = torch.stack(
        [T_LOCAL_CROP, torch.tensor([[0.5, 0.0, -10.0], [0.0, -0.5, 70.0], [0.0, 0.0, 1.0]], dtype=torch.float64)]
    )
    T_feat = feature_transform(T_crops)  # (2, 3, 3)
    cols, rows = torch.meshgrid(torch.arange(FEAT) + 0.5, torch.arange(FEAT) + 0.5, indexing="xy")
    pix = torch.stack([cols, rows, torch.ones_like(cols)], dim=-1).double()  # (H_a, W_a, 3) pixel centres
    F = torch.einsum("bij,hwj->bihw", T_feat, pix)[:, :2].float()  # (2, 2, H_a, W_a): local (x, y)
    centre = T_feat[:, :2, 2] + T_feat[:, :2, :2] @ torch.tensor([32.0, 32.0], dtype=torch.float64)
    poses = torch.cat(
        [
            centre[:, None].float() + 12 * (torch.rand(2, 20, 2, generator=gen) - 0.5),
            (torch.rand(2, 20, 1, generator=gen) - 0.5) * 4 * math.pi,
        ],  # headings beyond ±π too
        dim=-1,
    )
    patches = sample_patches(F.to(device), poses.to(device), T_feat.to(device), (bev, bev), res.to(device)).cpu()
    for b in range(2):
        cells = bev_cell_centres(bev, bev, float(res[b]), dtype=torch.float64)  # (bev, bev, 2) robot frame
        for n in range(20):
            x, y, th = poses[b, n].double()
            R = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
            expected = (cells @ R.T + torch.stack([x, y])).permute(2, 0, 1)  # (2, bev, bev)
            torch.testing.assert_close(patches[b, n].double(), expected, atol=2e-4, rtol=0)


def test_poses_off_the_crop_read_zeros():
    F = torch.randn(1, 3, FEAT, FEAT, generator=torch.Generator().manual_seed(1))
    poses = torch.tensor([[[200.0, 0.0, 0.3], [0.0, -120.0, 2.0]]])
    patches = sample_patches(F, poses, feature_transform(T_LOCAL_CROP)[None], (BEV, BEV), torch.tensor([RES]))
    assert patches.shape == (1, 2, 3, BEV, BEV) and (patches == 0).all()


def test_grid_is_float32_and_shaped_per_pose():
    poses = torch.zeros(3, 5, 3)
    grid = patch_grid(
        poses, feature_transform(T_LOCAL_CROP)[None].expand(3, 3, 3), (FEAT, FEAT), (BEV, 80), torch.full((3,), RES)
    )
    assert grid.shape == (3, 5, BEV, 80, 2) and grid.dtype == torch.float32
    # The anchor cell of a particle at the local origin (the crop's centre) reads normalised (0, 0);
    # heading 0 faces east, so the next cell up is one BEV cell (¼ feature pixel) east.
    np.testing.assert_allclose(grid[0, 0, BEV - 1, 40].numpy(), [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(grid[0, 0, BEV - 2, 40].numpy(), [2 * 0.25 / FEAT, 0.0], atol=1e-6)
