"""UPerNet (Xiao et al., ECCV 2018): a pyramid pooling module on the coarsest level plus an FPN.

Used twice: over the ground backbone's 1/4…1/32 levels, and over the BEV encoder's levels.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevpf_core.networks.layers import conv_norm_act

__all__ = ["PyramidPooling", "StridedAvgPool", "UPerNet"]

Pooling = Literal["adaptive", "strided"]
"""How the pyramid pooling module pools to s × s (`ModelConfig.upernet_pooling`)."""


class StridedAvgPool(nn.Module):
    """Average pooling to `scale` × `scale` with one window size: stride ⌊H/s⌋, kernel H − (s − 1)·⌊H/s⌋ (per axis).

    The authors' code pools so (a fixed-window stand-in for adaptive pooling); where s divides H it is
    adaptive average pooling, elsewhere the windows are wider and start elsewhere.

    Forward: `(B, C, H, W) -> (B, C, scale, scale)`; H, W ≥ scale.
    """

    def __init__(self, scale: int) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, x: Tensor) -> Tensor:
        height, width = x.shape[-2:]
        if min(height, width) < self.scale:
            raise ValueError(f"strided pooling to {self.scale}×{self.scale} needs an input at least that size, got "
                             f"{height}×{width}")
        stride = (height // self.scale, width // self.scale)
        kernel = (height - (self.scale - 1) * stride[0], width - (self.scale - 1) * stride[1])
        return F.avg_pool2d(x, kernel, stride=stride)


class PyramidPooling(nn.Module):
    """PPM: average-pool the input to s×s for each scale s, project, upsample back, fuse with the input.

    Args:
        in_channels, out_channels: of the input and of every projection and the output.
        scales: the pooled sizes.
        pooling: "adaptive" (adaptive average pooling) or "strided" (`StridedAvgPool`, the authors' code).
        dropout: channel dropout on the output (training only).

    Forward: `(B, C_in, H, W) -> (B, C_out, H, W)`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        scales: Sequence[int] = (1, 2, 3, 6),
        pooling: Pooling = "adaptive",
        dropout: float = 0.0,
    ):
        super().__init__()
        if pooling not in ("adaptive", "strided"):
            raise ValueError(f"pooling must be 'adaptive' or 'strided', got {pooling!r}")
        pool = nn.AdaptiveAvgPool2d if pooling == "adaptive" else StridedAvgPool
        self.stages = nn.ModuleList(
            nn.Sequential(pool(s), conv_norm_act(in_channels, out_channels, 1)) for s in scales
        )
        self.fuse = nn.Sequential(
            conv_norm_act(in_channels + len(scales) * out_channels, out_channels, 3), nn.Dropout2d(dropout)
        )

    def forward(self, x: Tensor) -> Tensor:
        size = x.shape[-2:]
        pooled = [F.interpolate(stage(x), size=size, mode="bilinear", align_corners=False) for stage in self.stages]
        return self.fuse(torch.cat([x, *pooled], dim=1))


class UPerNet(nn.Module):
    """Fuse a feature pyramid into one map at the finest level's resolution.

    Args:
        in_channels: channels of each input level, finest first.
        out_channels: channels of the output (and of every lateral / FPN map).
        pooling: of the pyramid pooling module, "adaptive" or "strided" (see `PyramidPooling`).
        dropout: channel dropout on the fused output (active in training only).

    Forward:
        levels: list of (B, in_channels[i], H_i, W_i), finest first (each level coarser than the last).
        returns: (B, out_channels, H_0, W_0).
    """

    def __init__(
        self, in_channels: Sequence[int], out_channels: int, *, pooling: Pooling = "adaptive", dropout: float = 0.0
    ) -> None:
        super().__init__()
        if len(in_channels) < 2:
            raise ValueError(f"UPerNet needs at least two levels, got {len(in_channels)}")
        self.ppm = PyramidPooling(in_channels[-1], out_channels, pooling=pooling, dropout=dropout)
        self.lateral = nn.ModuleList(conv_norm_act(c, out_channels, 1) for c in in_channels[:-1])
        self.smooth = nn.ModuleList(conv_norm_act(out_channels, out_channels, 3) for _ in in_channels[:-1])
        self.fuse = nn.Sequential(
            conv_norm_act(len(in_channels) * out_channels, out_channels, 3), nn.Dropout2d(dropout)
        )

    def forward(self, levels: Sequence[Tensor]) -> Tensor:
        if len(levels) != len(self.lateral) + 1:
            raise ValueError(f"UPerNet built for {len(self.lateral) + 1} levels, got {len(levels)}")
        laterals = [conv(x) for conv, x in zip(self.lateral, levels[:-1])] + [self.ppm(levels[-1])]
        for i in range(len(laterals) - 1, 0, -1):  # top-down: add each coarser map into the next finer one
            laterals[i - 1] = laterals[i - 1] + F.interpolate(
                laterals[i], size=laterals[i - 1].shape[-2:], mode="bilinear", align_corners=False
            )
        outs = [smooth(x) for smooth, x in zip(self.smooth, laterals[:-1])] + [laterals[-1]]
        size = outs[0].shape[-2:]
        outs = [outs[0]] + [F.interpolate(x, size=size, mode="bilinear", align_corners=False) for x in outs[1:]]
        return self.fuse(torch.cat(outs, dim=1))
