"""Aerial encoder: backbone + a light multi-scale decoder → the aerial feature map F at 1/4 of the crop
(paper Sec. III-C and IV-B, "Aerial encoder").

The decoder projects the 1/4, 1/8 and 1/16 levels with 1×1 convolutions, upsamples them to 1/4,
concatenates, and applies a shallow conv head. The paper reports this preserves pixel-level consistency
better than a UPerNet head (less blob-like features).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevpf_core.networks.backbone import Backbone
from bevpf_core.networks.layers import conv_norm_act

__all__ = ["AERIAL_FEATURE_STRIDE", "AerialDecoder", "AerialEncoder"]

AERIAL_FEATURE_STRIDE = 4
"""The aerial feature map has one pixel per 4 × 4 crop pixels."""


class AerialDecoder(nn.Module):
    """1×1 projections per level → bilinear upsampling to the finest level → concat → conv3×3-GN-SiLU → 1×1.

    Forward: levels (finest first) `[(B, C_i, H_i, W_i)]` → `(B, out_channels, H_0, W_0)`.
    """

    def __init__(self, in_channels: Sequence[int], proj_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        if len(in_channels) != len(proj_channels):
            raise ValueError(f"{len(in_channels)} input levels but {len(proj_channels)} projection widths")
        self.proj = nn.ModuleList(nn.Conv2d(c, p, 1, bias=False) for c, p in zip(in_channels, proj_channels))
        hidden = sum(proj_channels)
        self.head = nn.Sequential(conv_norm_act(hidden, hidden, 3), nn.Conv2d(hidden, out_channels, 1))

    def forward(self, levels: Sequence[Tensor]) -> Tensor:
        size = levels[0].shape[-2:]
        outs = [self.proj[0](levels[0])] + [
            F.interpolate(proj(x), size=size, mode="bilinear", align_corners=False)
            for proj, x in zip(self.proj[1:], levels[1:])
        ]
        return self.head(torch.cat(outs, dim=1))


class AerialEncoder(nn.Module):
    """The aerial crop → its feature map F.

    Args:
        architecture: timm backbone name.
        out_channels: D, channels of F.
        proj_channels: projection widths of the 1/4, 1/8 and 1/16 levels.
        weights_path: local safetensors checkpoint of the backbone, or None.
        frozen: freeze the backbone.

    Forward:
        crop: (B, 3, H_a·4, W_a·4) float RGB in [0, 1], north-up, sides multiples of 16.
        returns: F (B, D, H_a, W_a). Feature pixel (c, r) covers crop pixels [4c, 4c + 4) × [4r, 4r + 4),
            so its pixel → map-local transform is the crop's scaled by 4
            (`bevpf_core.networks.patch_sampler.feature_transform`).
    """

    def __init__(
        self,
        architecture: str,
        *,
        out_channels: int,
        proj_channels: Sequence[int] = (64, 64, 32),
        weights_path: Path | None = None,
        frozen: bool = True,
    ) -> None:
        super().__init__()
        self.backbone = Backbone(architecture, reductions=(4, 8, 16), weights_path=weights_path, frozen=frozen)
        self.decoder = AerialDecoder(self.backbone.channels, proj_channels, out_channels)

    def forward(self, crop: Tensor) -> Tensor:
        height, width = crop.shape[-2:]
        if height % 16 or width % 16:
            raise ValueError(f"aerial crop size must be a multiple of 16, got {height}×{width}")
        return self.decoder(self.backbone(crop))
