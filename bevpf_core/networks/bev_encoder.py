"""BEV encoder: refine the splatted BEV into matching features G, distinctiveness logits C and the
frame-level uncertainty (paper Sec. III-C, "BEV encoder").

Paper text: three residual blocks followed by UPerNet. Authors' code (the `paper` config): two residual
blocks (224² → 112² → 56²), three self-attention blocks over the 56² level with a 2-D sine/cosine
positional encoding, then a UPerNet over the three levels 224², 112², 56². Both are this module with
different `residual_blocks` / `attention_blocks` (`paper_fast` keeps the three residual blocks).
"""

from __future__ import annotations

from torch import Tensor, nn

from bevpf_core.networks.layers import ResidualBlock, SelfAttentionBlock, conv_norm_act, sinusoidal_position_encoding_2d
from bevpf_core.networks.upernet import Pooling, UPerNet

__all__ = ["BevEncoder"]


class BevEncoder(nn.Module):
    """Residual pyramid (+ optional self-attention) + UPerNet + a 1×1 head with D + 2 outputs.

    Args:
        in_channels: channels of the splatted BEV.
        hidden_channels: channels inside the encoder.
        feature_dim: D, channels of G.
        residual_blocks: stride-2 residual blocks; H_b and W_b must be multiples of 2**residual_blocks. The
            UPerNet fuses residual_blocks + 1 levels: the splatted BEV and each block's output.
        attention_blocks: self-attention blocks over the coarsest level (0: none).
        attention_heads: heads per attention block.
        positional_encoding: add the fixed 2-D sine/cosine encoding to the coarsest level before the
            attention blocks (ignored without them).
        pooling: the UPerNet's pyramid pooling, "adaptive" or "strided" (`upernet.PyramidPooling`).
        dropout: dropout in UPerNet, attention and the head (training only).

    Forward:
        bev: (B, in_channels, H_b, W_b) splatted BEV features.
        valid: (B, 1, H_b, W_b) bool, cells with at least one lifted point.
        returns:
            G: (B, D, H_b, W_b) BEV matching features (not normalised; scoring L2-normalises them).
            C_logits: (B, 1, H_b, W_b) distinctiveness logits; the distinctiveness map is sigmoid(C_logits).
            log_sigma2: (B,) frame-level uncertainty log σ², the mean of the uncertainty-evidence channel
                over the valid cells (0, i.e. σ² = 1, for a frame without valid cells).
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        feature_dim: int,
        *,
        residual_blocks: int = 3,
        attention_blocks: int = 0,
        attention_heads: int = 8,
        positional_encoding: bool = True,
        pooling: Pooling = "adaptive",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.positional_encoding = positional_encoding
        self.residual = nn.ModuleList(
            ResidualBlock(in_channels if i == 0 else hidden_channels, hidden_channels, stride=2)
            for i in range(residual_blocks)
        )
        self.attention = nn.ModuleList(
            SelfAttentionBlock(hidden_channels, heads=attention_heads, dropout=dropout) for _ in range(attention_blocks)
        )
        self.upernet = UPerNet(
            (in_channels, *[hidden_channels] * residual_blocks), hidden_channels, pooling=pooling, dropout=dropout
        )
        self.head = nn.Sequential(
            conv_norm_act(hidden_channels, hidden_channels, 3),
            nn.Dropout2d(dropout),
            nn.Conv2d(hidden_channels, feature_dim + 2, 1),
        )
        self.factor = 2**residual_blocks

    def forward(self, bev: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        height, width = bev.shape[-2:]
        if height % self.factor or width % self.factor:
            raise ValueError(f"BEV size {height}×{width} must be a multiple of {self.factor}")
        levels = [bev]
        for block in self.residual:
            levels.append(block(levels[-1]))
        if len(self.attention):
            x = levels[-1]
            batch, channels, h, w = x.shape
            if self.positional_encoding:
                x = x + sinusoidal_position_encoding_2d(channels, h, w, device=x.device, dtype=x.dtype)
            tokens = x.flatten(2).transpose(1, 2)  # (B, h·w, C), row-major over the level
            for block in self.attention:
                tokens = block(tokens)
            levels[-1] = tokens.transpose(1, 2).reshape(batch, channels, h, w)
        out = self.head(self.upernet(levels))  # (B, D + 2, H_b, W_b)
        G = out[:, : self.feature_dim]
        C_logits = out[:, self.feature_dim : self.feature_dim + 1]
        evidence = out[:, self.feature_dim + 1 :]
        mask = valid.to(evidence.dtype)
        log_sigma2 = (evidence * mask).sum(dim=(1, 2, 3)) / mask.sum(dim=(1, 2, 3)).clamp_min(1.0)
        return G, C_logits, log_sigma2
