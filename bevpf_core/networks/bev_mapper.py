"""BEV mapper: Lift-Splat with the depth image (paper Sec. III-C, "BEV mapper").

Each ground-feature pixel is lifted to 3-D with the depth image, moved into the robot frame, its height
dropped, and splatted into the BEV cell below it. Each cell holds the softmax-weighted average of the
features that fell into its vertical column, with per-point weight logits from a small net on
(feature, depth): a two-layer 1×1 MLP (paper text) or the authors' code's 3×3 conv + GroupNorm with a learnt
temperature (`weight_net`). `BevMapper.forward` is the one implementation of the lift-splat; the ONNX
export runs it with a different (same-valued) splat function (`networks.export.splat_softmax_scatter`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevpf_core.geometry.camera import backproject, camera_to_robot
from bevpf_core.networks.bev_grid import robot_to_bev_index
from bevpf_core.networks.layers import group_norm

__all__ = ["BevMapper", "SplatFn", "WeightNet", "lift_feature_pixels", "splat_softmax"]

WeightNet = Literal["mlp", "conv3x3"]
"""The form of the splat weight net (`ModelConfig.lift_weight_net`)."""

SplatFn = Callable[[Tensor, Tensor, Tensor, int], tuple[Tensor, Tensor]]
"""`(values (B, P, C), logits (B, P), cell (B, P), num_cells) -> (averaged, occupied)`, as `splat_softmax`."""


def lift_feature_pixels(
    depth_m: Tensor,
    K: Tensor,
    T_robot_camera: Tensor,
    feature_hw: tuple[int, int],
    image_hw: tuple[int, int],
    *,
    min_depth_m: float = 0.1,
    max_depth_m: float = 100.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Lift every feature pixel to a 3-D point in the robot frame, with the depth image.

    Args:
        depth_m: (B, H_d, W_d) z-depth in metres registered to the image (same field of view, any
            resolution); 0, NaN or out-of-range values are invalid.
        K: (B, 3, 3) intrinsics of the image of size `image_hw` (pixel centres at integers, OpenCV).
        T_robot_camera: (B, 4, 4) camera optical → robot.
        feature_hw: (H_f, W_f) of the feature map; feature pixel (i, j) covers the image block
            rows [i·H/H_f, (i+1)·H/H_f), cols [j·W/W_f, (j+1)·W/W_f). It is lifted with the depth
            pixel nearest to the block's centre, at that depth pixel's centre (so with depth at the
            feature resolution, exactly at the block's centre).
        image_hw: (H, W) of the image K belongs to.
        min_depth_m, max_depth_m: the valid depth range.

    Returns:
        points_robot: (B, H_f·W_f, 3) float32 robot-frame points (x forward, y left, z up), row-major
            over the feature map; invalid points hold finite garbage (mask them with `valid`).
        depth_f: (B, H_f·W_f) float32 depth of each point (0 where invalid).
        valid: (B, H_f·W_f) bool.
    """
    batch, depth_h, depth_w = depth_m.shape
    feat_h, feat_w = feature_hw
    img_h, img_w = image_hw
    device = depth_m.device
    # The depth pixel nearest to each feature-pixel centre; the point is lifted at that depth pixel's
    # own centre, so it is a true surface point even when depth and features differ in resolution.
    depth_rows = torch.clamp(((torch.arange(feat_h, device=device) + 0.5) * depth_h / feat_h).long(), max=depth_h - 1)
    depth_cols = torch.clamp(((torch.arange(feat_w, device=device) + 0.5) * depth_w / feat_w).long(), max=depth_w - 1)
    depth_f = depth_m.float()[:, depth_rows][:, :, depth_cols]  # (B, H_f, W_f)
    valid = torch.isfinite(depth_f) & (depth_f >= min_depth_m) & (depth_f <= max_depth_m)
    depth_f = torch.where(valid, depth_f, torch.zeros_like(depth_f))
    # Those depth-pixel centres in the image's pixel coordinates (integer-centred): u = (j + ½)·W/W_d − ½.
    v = (depth_rows.float() + 0.5) * (img_h / depth_h) - 0.5
    u = (depth_cols.float() + 0.5) * (img_w / depth_w) - 0.5
    uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)  # (H_f, W_f, 2) as (u, v)
    K = K.to(device=device, dtype=torch.float32)[:, None, None]  # (B, 1, 1, 3, 3): one K per image
    points_cam = backproject(uv, depth_f, K)  # (B, H_f, W_f, 3)
    T = T_robot_camera.to(device=device, dtype=torch.float32)[:, None, None]  # (B, 1, 1, 4, 4)
    points_robot = camera_to_robot(points_cam, T)
    return points_robot.reshape(batch, -1, 3), depth_f.reshape(batch, -1), valid.reshape(batch, -1)


def splat_softmax(values: Tensor, logits: Tensor, cell: Tensor, num_cells: int) -> tuple[Tensor, Tensor]:
    """Per-cell softmax-weighted average of point values, by scatter (no loop over points or cells).

    Args:
        values: (B, P, C) point features.
        logits: (B, P) point weight logits; a cell's weights are the softmax of its points' logits.
        cell: (B, P) int64 cell index in [0, num_cells), or -1 for points to drop.
        num_cells: cells per batch element.

    Returns:
        averaged: (B, num_cells, C) float32; empty cells are 0.
        occupied: (B, num_cells) bool, cells with at least one point.
    """
    batch, points, channels = values.shape
    device = values.device
    # One flat index over all batch elements; dropped points go to a spare slot past the end.
    offset = torch.arange(batch, device=device)[:, None] * num_cells
    flat = torch.where(cell >= 0, cell + offset, batch * num_cells).reshape(-1)
    logits = logits.float().reshape(-1)
    slots = batch * num_cells + 1
    # Stable softmax: subtract each cell's max logit (a constant per cell, so no gradient is needed).
    cell_max = torch.full((slots,), -torch.inf, device=device).scatter_reduce(
        0, flat, logits.detach(), reduce="amax", include_self=True
    )
    weights = torch.exp(logits - cell_max[flat])  # (B·P,), in (0, 1]; the max of each cell is 1
    denom = torch.zeros(slots, device=device).index_add(0, flat, weights)
    numer = torch.zeros(slots, channels, device=device).index_add(
        0, flat, weights[:, None] * values.float().reshape(-1, channels)
    )
    occupied = denom[:-1] > 0
    averaged = numer[:-1] / denom[:-1].clamp_min(1.0)[:, None]  # occupied cells have denom ≥ 1
    return averaged.reshape(batch, num_cells, channels), occupied.reshape(batch, num_cells)


class BevMapper(nn.Module):
    """Lift ground features with depth and splat them into the BEV grid.

    Args:
        channels: C of the ground feature map (and of the BEV output).
        bev_hw: (H_b, W_b) of the BEV grid.
        min_depth_m, max_depth_m: the valid depth range; `max_depth_m` also scales the depth fed to
            the weight net.
        upsample: bilinearly upsample the features by this factor before lifting (more points per frame;
            the image's stride lifts every pixel, as the authors' code does).
        weight_net: the per-point weight logits from (feature, depth / max_depth): "mlp" (paper text):
            1×1 conv → SiLU → 1×1 conv, per point; "conv3x3" (authors' code): 3×3 conv (no bias) →
            GroupNorm → SiLU → 1×1 conv, divided by a learnt temperature exp(log_temperature) (init 1).
            Both are max(C / 2, 8) wide inside.

    Forward:
        features: (B, C, H_f, W_f) ground features.
        depth_m: (B, H_d, W_d) metres, registered to the image (any resolution); 0 = invalid.
        K: (B, 3, 3) intrinsics of the image of size `image_hw`.
        T_robot_camera: (B, 4, 4) camera optical → robot.
        res_m_per_px: (B,) cell size (the map's metres per pixel).
        image_hw: (H, W) of the image the features came from.
        splat: the scatter of the per-cell softmax average (default `splat_softmax`; the ONNX export
            passes `splat_softmax_scatter`, the same values with export-safe scatters).
        returns: bev (B, C, H_b, W_b) float32, empty cells 0; valid (B, 1, H_b, W_b) bool, cells with ≥ 1 point.

    Convention: the BEV grid of `bevpf_core.networks.bev_grid`; the point height (robot z) is dropped.
    Gradients reach the features and the weight net, never the geometry (depth, K, T are constants).
    """

    def __init__(
        self,
        channels: int,
        *,
        bev_hw: tuple[int, int],
        min_depth_m: float = 0.1,
        max_depth_m: float = 100.0,
        upsample: int = 1,
        weight_net: WeightNet = "mlp",
    ) -> None:
        super().__init__()
        self.bev_hw = tuple(bev_hw)
        self.min_depth_m = min_depth_m
        self.max_depth_m = max_depth_m
        self.upsample = upsample
        self.weight_net = weight_net
        hidden = max(channels // 2, 8)
        if weight_net == "mlp":
            self.weight_mlp = nn.Sequential(  # per point: (feature, depth / max_depth) → weight logit
                nn.Conv2d(channels + 1, hidden, 1), nn.SiLU(inplace=True), nn.Conv2d(hidden, 1, 1)
            )
        elif weight_net == "conv3x3":
            self.weight_conv = nn.Sequential(  # over each point's 3 × 3 neighbourhood on the lifted grid
                nn.Conv2d(channels + 1, hidden, 3, padding=1, bias=False),
                group_norm(hidden),
                nn.SiLU(inplace=True),
                nn.Conv2d(hidden, 1, 1),
            )
            self.log_temperature = nn.Parameter(torch.zeros(()))
        else:
            raise ValueError(f"weight_net must be 'mlp' or 'conv3x3', got {weight_net!r}")

    def point_logits(self, features: Tensor, depth_in: Tensor) -> Tensor:
        """(B, C, H, W) features and (B, 1, H, W) depth / max_depth → (B, 1, H, W) splat weight logits."""
        x = torch.cat([features, depth_in], dim=1)
        if self.weight_net == "mlp":
            return self.weight_mlp(x)
        return self.weight_conv(x) / torch.exp(self.log_temperature)

    def forward(
        self,
        features: Tensor,
        depth_m: Tensor,
        K: Tensor,
        T_robot_camera: Tensor,
        res_m_per_px: Tensor,
        image_hw: tuple[int, int],
        splat: SplatFn = splat_softmax,
    ) -> tuple[Tensor, Tensor]:
        if self.upsample > 1:
            features = F.interpolate(features, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        batch, channels, feat_h, feat_w = features.shape
        bev_h, bev_w = self.bev_hw
        points, depth_f, valid = lift_feature_pixels(
            depth_m.detach(),
            K.detach(),
            T_robot_camera.detach(),
            (feat_h, feat_w),
            image_hw,
            min_depth_m=self.min_depth_m,
            max_depth_m=self.max_depth_m,
        )
        res = res_m_per_px.detach().to(points.device, torch.float32).reshape(batch, 1)
        row, col, inside = robot_to_bev_index(points[..., :2], bev_h, bev_w, res)
        cell = torch.where(valid & inside, row * bev_w + col, -1)  # (B, P)
        depth_in = (depth_f / self.max_depth_m).reshape(batch, 1, feat_h, feat_w).to(features.dtype)
        logits = self.point_logits(features, depth_in)  # (B, 1, H_f, W_f)
        values = features.flatten(2).transpose(1, 2)  # (B, P, C), P = H_f·W_f row-major like `points`
        bev, occupied = splat(values, logits.flatten(1), cell, bev_h * bev_w)
        bev = bev.transpose(1, 2).reshape(batch, channels, bev_h, bev_w)
        return bev, occupied.reshape(batch, 1, bev_h, bev_w)
