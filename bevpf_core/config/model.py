"""The schema of the BEV-Patch network config (`configs/model/*.yaml`).

The defaults are the `paper_fast` network: the published sizes (paper Sec. III-C and IV-B, docs/design.md §3.2)
with the cheaper choices every checkpoint made before `lift_weight_net`, `bev_positional_encoding` and
`upernet_pooling` existed (so a stored config without them rebuilds unchanged). Where the paper's text and the
authors' released code differ, a field selects between them; its description says which is which.
`bevpf_core.networks.model` holds the registered configs (`paper`: the authors' code exactly; `paper_fast`,
`lite`) as factory functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from bevpf_core.config.base import Schema


class ModelConfig(Schema):
    """The BEV-Patch network: ground encoder, BEV mapper, BEV encoder, aerial encoder, patch scoring."""

    name: str = Field("paper_fast", description="Label of this architecture (the registry key it was built from).")

    # Ground encoder (backbone + UPerNet).
    ground_backbone: str = Field(
        "convnext_tiny.dinov3_lvd1689m",
        description="timm model name of the ground backbone; a pretrained tag (paper: DINOv3 ConvNeXt-Tiny) "
        "picks the input normalisation, the weights come only from `ground_weights_path`.",
    )
    ground_weights_path: Path | None = Field(
        None,
        description="Local timm safetensors checkpoint of the ground backbone (e.g. the `model.safetensors` of "
        "`timm/convnext_tiny.dinov3_lvd1689m`); None: random init.",
    )
    freeze_ground_backbone: bool = Field(True, description="Keep the ground backbone frozen (paper: frozen).")
    ground_image_px: int = Field(512, gt=0, multiple_of=32, description="Side of the square ground image.")
    ground_feature_stride: Literal[4, 8] = Field(
        4, description="Stride of the UPerNet output (it fuses the backbone levels from this stride to 1/32)."
    )
    ground_hidden_dim: int = Field(128, gt=0, description="Channels of the UPerNet output and the lifted BEV.")

    # BEV mapper (Lift-Splat).
    lift_upsample: int = Field(
        1,
        ge=1,
        description="Upsample the ground features (bilinear) by this factor before lifting (1: lift at feature "
        "resolution). The authors' code lifts every depth pixel: features upsampled to the depth image, which is "
        "the ground image's size here, i.e. ground_feature_stride (4: 128² → 512² for `paper`).",
    )
    lift_weight_net: Literal["mlp", "conv3x3"] = Field(
        "mlp",
        description="The per-point splat weight net on (feature, depth / max_depth): 'mlp' (paper text, "
        "'a two-layer MLP'): 1×1 conv → SiLU → 1×1 conv; 'conv3x3' (authors' code): 3×3 conv (no bias) → "
        "GroupNorm → SiLU → 1×1 conv, logits divided by a learnt temperature.",
    )
    lift_min_depth_m: float = Field(0.1, ge=0, description="Depth below this is invalid for lifting.")
    lift_max_depth_m: float = Field(
        100.0, gt=0, description="Depth above this is invalid; also the scale of the depth input to the weight MLP."
    )

    # BEV encoder.
    bev_cells: int = Field(224, gt=0, description="Side of the square BEV grid (H_b = W_b), in map pixels.")
    bev_hidden_dim: int = Field(128, gt=0, description="Channels inside the BEV encoder.")
    bev_residual_blocks: int = Field(
        3,
        ge=1,
        description="Stride-2 residual blocks (paper text: 3; authors' code: 2); the BEV UPerNet fuses the "
        "splatted BEV and each block's output (residual blocks + 1 levels: authors' code 3).",
    )
    bev_attention_blocks: int = Field(
        0,
        ge=0,
        description="Self-attention blocks over the coarsest level, after the residual blocks (paper text: 0; "
        "authors' code: 3, at 224 / 4 = 56²).",
    )
    bev_attention_heads: int = Field(8, gt=0, description="Heads of each self-attention block (authors' code: 8).")
    bev_positional_encoding: bool = Field(
        True,
        description="Add the fixed 2-D sine/cosine position encoding to the coarsest level before the attention "
        "blocks (authors' code: yes); no effect without attention blocks.",
    )
    upernet_pooling: Literal["adaptive", "strided"] = Field(
        "adaptive",
        description="Pooling of the pyramid pooling module (scales 1, 2, 3, 6) of both UPerNets: 'adaptive' "
        "(adaptive average pooling, UPerNet's definition); 'strided' (authors' code): average pooling with "
        "stride ⌊H/s⌋ and kernel H − (s − 1)·⌊H/s⌋, which differs where s does not divide H (s = 6 of the ground "
        "encoder's 16², s = 3 and 6 of the BEV encoder's 56²).",
    )

    # Aerial encoder.
    aerial_backbone: str = Field(
        "convnext_tiny.dinov3_lvd1689m", description="timm model name of the aerial backbone (as `ground_backbone`)."
    )
    aerial_weights_path: Path | None = Field(
        None, description="Local timm safetensors checkpoint of the aerial backbone; None: random init."
    )
    freeze_aerial_backbone: bool = Field(True, description="Keep the aerial backbone frozen (authors' code: frozen).")
    aerial_crop_px: int = Field(768, gt=0, multiple_of=16, description="Side of the square aerial crop.")
    aerial_proj_dims: tuple[int, int, int] = Field(
        (64, 64, 32), description="1×1 projection channels of the 1/4, 1/8 and 1/16 aerial levels."
    )

    # Matching.
    feature_dim: int = Field(32, gt=0, description="Channels D of the matched feature maps G and F.")
    dropout: float = Field(0.1, ge=0, lt=1, description="Dropout in the UPerNet and BEV heads (training only).")
    score_normalization: Literal["valid_cells", "grid_cells"] = Field(
        "valid_cells",
        description="'valid_cells' (authors' code): sum over valid BEV cells / their number; 'grid_cells' "
        "(paper, Eq. 3): sum over all H_b·W_b cells / H_b·W_b.",
    )
    score_memory_budget_mib: float = Field(
        256.0, gt=0, description="Upper bound on the working memory of the patch scoring; particles are scored in chunks "
        "that fit it (on the CPU chunks are further capped at `networks.scoring.CPU_CHUNK_BYTES`, 2 MiB).",
    )

    @model_validator(mode="after")
    def _bev_divisible(self) -> ModelConfig:
        factor = 2**self.bev_residual_blocks
        if self.bev_cells % factor:
            raise ValueError(f"bev_cells={self.bev_cells} must be a multiple of 2**bev_residual_blocks = {factor}")
        if self.bev_attention_blocks and (self.bev_hidden_dim % 4 or self.bev_hidden_dim % self.bev_attention_heads):
            raise ValueError(
                f"bev_hidden_dim={self.bev_hidden_dim} must be a multiple of 4 (2-D positional encoding) and of "
                f"bev_attention_heads={self.bev_attention_heads}"
            )
        if self.upernet_pooling == "strided":
            coarsest = {
                "ground_image_px": self.ground_image_px // 32,
                "bev_cells": self.bev_cells // factor,
            }
            small = {k: v for k, v in coarsest.items() if v < 6}
            if small:
                raise ValueError(
                    f"upernet_pooling='strided' pools the coarsest UPerNet level to 6 × 6 with a fixed stride, so "
                    f"it needs ≥ 6 cells there; got {', '.join(f'{v} from {k}' for k, v in small.items())}"
                )
        return self
