"""Small building blocks shared by the networks: conv-norm-act, residual and self-attention blocks.

GroupNorm everywhere: its statistics do not depend on the batch, so a network trained with batches of 4
behaves the same on the single frame the filter feeds it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with the most groups (≤ 32) that still leave ≥ 8 channels per group."""
    for groups in (32, 16, 8, 4, 2):
        if channels % groups == 0 and channels // groups >= 8:
            return nn.GroupNorm(groups, channels)
    return nn.GroupNorm(1, channels)


def conv_norm_act(in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1) -> nn.Sequential:
    """Conv (no bias) → GroupNorm → SiLU, 'same' padding for odd kernels."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
        group_norm(out_channels),
        nn.SiLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    """Pre-activation residual block: (GN → SiLU → conv3×3) × 2 plus a (1×1 strided) skip.

    Forward: `(B, C_in, H, W) -> (B, C_out, ⌈H/stride⌉, ⌈W/stride⌉)`.
    """

    def __init__(self, in_channels: int, out_channels: int, *, stride: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(
            group_norm(in_channels),
            nn.SiLU(),
            nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            group_norm(out_channels),
            nn.SiLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
        )
        if stride != 1 or in_channels != out_channels:
            self.skip: nn.Module = nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)
        else:
            self.skip = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x) + self.skip(x)


def sinusoidal_position_encoding_2d(channels: int, height: int, width: int, *, device=None, dtype=None) -> Tensor:
    """Fixed 2-D sine/cosine position encoding.

    The first half of the channels encodes the row, the second half the column, each as interleaved
    (sin, cos) pairs at geometrically spaced frequencies (Vaswani et al., per axis).

    Args:
        channels: number of channels; a multiple of 4.
        height, width: grid size.

    Returns:
        (channels, height, width) encoding.
    """
    if channels % 4:
        raise ValueError(f"2-D position encoding needs channels divisible by 4, got {channels}")
    half = channels // 2
    inv_freq = torch.exp(torch.arange(0, half, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / half))
    rows = torch.arange(height, device=device, dtype=torch.float32)[:, None] * inv_freq  # (H, half/2)
    cols = torch.arange(width, device=device, dtype=torch.float32)[:, None] * inv_freq  # (W, half/2)
    pe_rows = torch.stack([rows.sin(), rows.cos()], dim=-1).flatten(1)  # (H, half), interleaved sin/cos
    pe_cols = torch.stack([cols.sin(), cols.cos()], dim=-1).flatten(1)  # (W, half)
    pe = torch.cat(
        [pe_rows[:, None, :].expand(height, width, half), pe_cols[None, :, :].expand(height, width, half)], dim=-1
    )  # (H, W, C)
    return pe.permute(2, 0, 1).to(dtype or torch.float32)


class SelfAttentionBlock(nn.Module):
    """Pre-norm transformer block over a token sequence, in the authors' code's form:
    x + Attention(query = LN_q(x), keys / values = LN_kv(x)), then x + MLP(LN(x)).

    The query and the keys / values have LayerNorms of their own; their projections have no bias, the output
    projection has one; the MLP (Linear → SiLU → Linear, `mlp_ratio` × wider inside) has no biases. Dropout
    (training only) on the attention weights, after the output projection and after each MLP layer.

    Forward: `(B, L, C) -> (B, L, C)`.
    """

    def __init__(self, channels: int, *, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"self-attention channels ({channels}) must be a multiple of the heads ({heads})")
        self.heads = heads
        self.dropout = dropout
        self.norm_query = nn.LayerNorm(channels)
        self.norm_source = nn.LayerNorm(channels)
        self.to_query = nn.Linear(channels, channels, bias=False)
        self.to_key_value = nn.Linear(channels, 2 * channels, bias=False)
        self.out_proj = nn.Sequential(nn.Linear(channels, channels), nn.Dropout(dropout))
        self.norm_mlp = nn.LayerNorm(channels)
        hidden = int(channels * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden, bias=False),
            nn.SiLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, channels, bias=False),
            nn.Dropout(dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        batch, length, channels = x.shape
        query = self.to_query(self.norm_query(x))
        key, value = self.to_key_value(self.norm_source(x)).chunk(2, dim=-1)
        query, key, value = (t.reshape(batch, length, self.heads, -1).transpose(1, 2) for t in (query, key, value))
        attended = F.scaled_dot_product_attention(query, key, value, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.out_proj(attended.transpose(1, 2).reshape(batch, length, channels))
        return x + self.mlp(self.norm_mlp(x))
