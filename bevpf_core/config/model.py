"""The schema of the BEV-Patch network config (`configs/model/*.yaml`)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from bevpf_core.config.base import Schema


class ModelConfig(Schema):
    """The BEV-Patch network (paper Sec. III-C)."""

    name: str = Field("lite", description="A registered architecture name.")
    backbone: str = Field("convnext_tiny.dinov3_lvd1689m", description="timm backbone name.")
    pretrained_path: Path | None = Field(None, description="Local timm safetensors checkpoint of the backbone.")
    freeze_backbone: bool = Field(True, description="Keep the ground backbone frozen.")
    ground_image_px: int = Field(512, gt=0, description="Side of the (square) ground image input.")
    aerial_crop_px: int = Field(768, gt=0, description="Side of the aerial crop input.")
    bev_cells: int = Field(224, gt=0, description="Side of the BEV grid, in map pixels.")
    feature_dim: int = Field(32, gt=0, description="Channels D of the matched feature maps.")
