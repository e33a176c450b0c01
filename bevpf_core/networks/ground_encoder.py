"""Ground encoder: a (frozen) timm backbone and a UPerNet head → one feature map of the onboard image."""

from __future__ import annotations

from pathlib import Path

from torch import Tensor, nn

from bevpf_core.networks.backbone import Backbone
from bevpf_core.networks.upernet import Pooling, UPerNet

__all__ = ["GroundEncoder"]


class GroundEncoder(nn.Module):
    """Backbone levels from `stride` to 1/32 fused by UPerNet into a map at 1/`stride` of the image.

    Args:
        architecture: timm backbone name.
        out_channels: channels of the output map.
        stride: resolution of the output relative to the image (4 or 8).
        weights_path: local safetensors checkpoint of the backbone (see `Backbone`), or None.
        frozen: freeze the backbone (the UPerNet head always trains).
        pooling: the UPerNet's pyramid pooling, "adaptive" or "strided" (`upernet.PyramidPooling`).
        dropout: dropout of the UPerNet head.

    Forward:
        image: (B, 3, H, W) float RGB in [0, 1], H and W multiples of 32.
        returns: (B, out_channels, H / stride, W / stride).
    """

    def __init__(
        self,
        architecture: str,
        *,
        out_channels: int,
        stride: int = 4,
        weights_path: Path | None = None,
        frozen: bool = True,
        pooling: Pooling = "adaptive",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        reductions = tuple(r for r in (4, 8, 16, 32) if r >= stride)
        self.backbone = Backbone(architecture, reductions=reductions, weights_path=weights_path, frozen=frozen)
        self.head = UPerNet(self.backbone.channels, out_channels, pooling=pooling, dropout=dropout)
        self.stride = stride

    def forward(self, image: Tensor) -> Tensor:
        height, width = image.shape[-2:]
        if height % 32 or width % 32:
            raise ValueError(f"ground image size must be a multiple of 32, got {height}×{width}")
        return self.head(self.backbone(image))
