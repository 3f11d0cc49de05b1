"""Cross-view transformer (CVT) of SurroundDepth, one per encoder level.

For level k with features X_k (B*N, C, H, W) of N views:
1. a depthwise-separable convolution (depthwise kernel = stride = H/h, then pointwise)
   summarises X_k onto a small grid (h, w) with the same C channels;
2. learnable positional encodings for view, row and column (PE_N, PE_H, PE_W) are added;
3. Z pre-norm transformer blocks (multi-head self-attention with torch's
   scaled_dot_product_attention, then an MLP) run over the joint sequence of all N*h*w tokens,
   so every view attends to every other;
4. a depthwise-separable transposed convolution brings the tokens back to (H, W), and
   D_k = X_k + X_k^out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Block(nn.Module):
    """Pre-norm transformer block: x + MHSA(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 2.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"channels {dim} not divisible by {heads} heads")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, C)
        B, T, C = x.shape
        q, k, v = (
            self.qkv(self.norm1(x))
            .view(B, T, 3, self.heads, C // self.heads)
            .permute(2, 0, 3, 1, 4)
        )
        attn = F.scaled_dot_product_attention(q, k, v)  # (B, heads, T, C / heads)
        x = x + self.proj(attn.transpose(1, 2).reshape(B, T, C))
        return x + self.mlp(self.norm2(x))


class DepthwisePatchExpand(nn.Module):
    """Depthwise transposed convolution with kernel = stride, written as a broadcast product.

    Each token becomes an (sh, sw) patch scaled by its channel's kernel: exactly what
    nn.ConvTranspose2d(C, C, (sh, sw), (sh, sw), groups=C) computes, several times faster on
    the CPU, where PyTorch has no fast path for grouped transposed convolutions.
    """

    def __init__(self, channels: int, stride: tuple[int, int]):
        super().__init__()
        self.stride = stride
        # its initialisation
        ref = nn.ConvTranspose2d(channels, channels, stride, stride, groups=channels)
        self.weight = nn.Parameter(ref.weight.detach()[:, 0].clone())  # (C, sh, sw)
        self.bias = nn.Parameter(ref.bias.detach().clone())

    def forward(self, y: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        """(B, C, h, w) -> (B, C, h*sh, w*sw); plus `residual` (same output shape) if given,
        fused into the one pass over the full-resolution map (it is the CVT's memory cost)."""
        B, C, h, w = y.shape
        sh, sw = self.stride
        patches = y[:, :, :, None, :, None]
        kernel = self.weight[None, :, None, :, None, :]
        bias = self.bias[None, :, None, None, None, None]
        if residual is None:
            return (patches * kernel + bias).reshape(B, C, h * sh, w * sw)
        out = residual.view(B, C, h, sh, w, sw) + bias
        return out.addcmul_(patches, kernel).view(B, C, h * sh, w * sw)


class CrossViewTransformer(nn.Module):
    """(B*N, C, H, W) -> (B*N, C, H, W), mixing information across the N views."""

    def __init__(
        self,
        channels: int,
        num_views: int,
        size: tuple[int, int],
        grid: tuple[int, int],
        depth: int = 8,
        heads: int = 8,
        mlp_ratio: float = 2.0,
    ):
        super().__init__()
        H, W = size
        h, w = grid
        if H % h or W % w:
            raise ValueError(f"level size {H}x{W} is not a multiple of the CVT grid {h}x{w}")
        self.num_views, self.grid = num_views, grid
        sh, sw = H // h, W // w
        self.down = nn.Sequential(
            nn.Conv2d(channels, channels, (sh, sw), (sh, sw), groups=channels),
            nn.Conv2d(channels, channels, 1),
        )
        self.pe_view = nn.Parameter(torch.zeros(num_views, channels))
        self.pe_row = nn.Parameter(torch.zeros(h, channels))
        self.pe_col = nn.Parameter(torch.zeros(w, channels))
        for p in (self.pe_view, self.pe_row, self.pe_col):
            nn.init.trunc_normal_(p, std=0.02)
        self.blocks = nn.Sequential(*[Block(channels, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(channels)
        self.up = nn.Sequential(
            nn.Conv2d(channels, channels, 1), DepthwisePatchExpand(channels, (sh, sw))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        BN, C, H, W = x.shape
        N = self.num_views
        B = BN // N
        h, w = self.grid
        y = self.down(x)  # (B*N, C, h, w)
        # (B*N, C, h, w) -> (B, N, h, w, C): views are contiguous blocks of the batch.
        tokens = y.view(B, N, C, h, w).permute(0, 1, 3, 4, 2)
        tokens = (
            tokens
            + self.pe_view[None, :, None, None]
            + self.pe_row[None, None, :, None]
            + self.pe_col[None, None, None]
        )
        tokens = self.norm(self.blocks(tokens.reshape(B, N * h * w, C)))
        y = tokens.view(B, N, h, w, C).permute(0, 1, 4, 2, 3).reshape(BN, C, h, w)
        pointwise, expand = self.up
        return expand(pointwise(y), residual=x)  # D_k = X_k + up(y)
