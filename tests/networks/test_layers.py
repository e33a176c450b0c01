"""The building blocks the `paper` config takes from the authors' code: the self-attention block, the
2-D positional encoding and the fixed-stride pyramid pooling, each against its formula written out here."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from bevpf_core.networks.layers import SelfAttentionBlock, sinusoidal_position_encoding_2d
from bevpf_core.networks.upernet import PyramidPooling, StridedAvgPool


def test_self_attention_block_is_the_authors_pre_norm_form(seeded):
    """x + proj(softmax(q kᵀ / √d) v) with q from LN_q(x), k and v from LN_kv(x); then x + MLP(LN(x))."""
    channels, heads, length = 16, 4, 10
    block = SelfAttentionBlock(channels, heads=heads).eval()
    for norm in (block.norm_query, block.norm_source, block.norm_mlp):  # distinct norms must matter
        torch.nn.init.normal_(norm.weight)
        torch.nn.init.normal_(norm.bias)
    x = torch.randn(2, length, channels, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        q = block.norm_query(x) @ block.to_query.weight.T
        kv = block.norm_source(x) @ block.to_key_value.weight.T
        k, v = kv[..., :channels], kv[..., channels:]
        d = channels // heads
        out = torch.empty_like(x)
        for h in range(heads):
            part = slice(h * d, (h + 1) * d)
            weights = torch.softmax(q[..., part] @ k[..., part].transpose(1, 2) / math.sqrt(d), dim=-1)
            out[..., part] = weights @ v[..., part]
        y = x + out @ block.out_proj[0].weight.T + block.out_proj[0].bias
        fc1, fc2 = block.mlp[0], block.mlp[3]
        expected = y + F.silu(block.norm_mlp(y) @ fc1.weight.T) @ fc2.weight.T
        torch.testing.assert_close(block(x), expected, rtol=1e-5, atol=1e-5)
    assert block.to_query.bias is None and block.to_key_value.bias is None and fc1.bias is None and fc2.bias is None
    with pytest.raises(ValueError, match=r"channels \(18\) must be a multiple of the heads \(4\)"):
        SelfAttentionBlock(18, heads=4)


def test_positional_encoding_interleaves_sine_and_cosine_per_axis():
    """Channels [0, C/2) encode the row, [C/2, C) the column; pair k is (sin, cos) of pos · 10000^(−2k / (C/2))."""
    channels, height, width = 8, 5, 7
    pe = sinusoidal_position_encoding_2d(channels, height, width)
    half = channels // 2
    for k in range(half // 2):
        freq = 10000.0 ** (-2 * k / half)
        rows = torch.arange(height, dtype=torch.float32)[:, None].expand(height, width) * freq
        cols = torch.arange(width, dtype=torch.float32)[None, :].expand(height, width) * freq
        torch.testing.assert_close(pe[2 * k], rows.sin())
        torch.testing.assert_close(pe[2 * k + 1], rows.cos())
        torch.testing.assert_close(pe[half + 2 * k], cols.sin())
        torch.testing.assert_close(pe[half + 2 * k + 1], cols.cos())


def test_strided_pooling_uses_one_window_size():
    """At 56 cells and s = 3: stride 18, windows of 20 at 0, 18, 36 (adaptive pooling: [0, 19), [18, 38),
    [37, 56)); where s divides the side both are the plain block means."""
    x = torch.randn(1, 2, 56, 56, generator=torch.Generator().manual_seed(1))
    pooled = StridedAvgPool(3)(x)
    starts = (0, 18, 36)
    expected = torch.stack(
        [torch.stack([x[..., r : r + 20, c : c + 20].mean(dim=(-2, -1)) for c in starts], -1) for r in starts], -2
    )
    torch.testing.assert_close(pooled, expected)
    assert not torch.allclose(pooled, F.adaptive_avg_pool2d(x, 3))
    for scale in (1, 2, 4, 7):
        torch.testing.assert_close(StridedAvgPool(scale)(x), F.adaptive_avg_pool2d(x, scale))
    with pytest.raises(ValueError, match=r"pooling to 6×6 needs an input at least that size, got 4×4"):
        StridedAvgPool(6)(x[..., :4, :4])


def test_pyramid_pooling_keeps_its_parameter_names_whatever_the_pooling(seeded):
    """The pooling holds no weights: 'adaptive' and 'strided' modules have the same state dict keys and shapes,
    so the shipped checkpoints (adaptive) load as before."""
    shapes = [
        {k: v.shape for k, v in PyramidPooling(8, 4, pooling=pooling).state_dict().items()}
        for pooling in ("adaptive", "strided")
    ]
    assert shapes[0] == shapes[1]
    with pytest.raises(ValueError, match="pooling must be 'adaptive' or 'strided', got 'max'"):
        PyramidPooling(8, 4, pooling="max")
