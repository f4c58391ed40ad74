"""Building blocks of the policy trunk: 3D rotary position embeddings, an attention layer with
optional RoPE and AdaLN, density-based token sampling and the sinusoidal time embedding.

Shapes: tokens [B, N, D]; positions [B, N, 3] world metres; masks [B, N] bool, True = valid.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def rope_3d(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """3DFA's 3D RoPE on full-width tokens ``x`` [B, N, D] (D divisible by 6) at world positions
    ``pos`` [B, N, 3]: D/3 channels per axis, each consecutive pair (2i, 2i+1) rotated by the
    angle pos_axis * 10000^(-2i / (D/3)). Then <rope(q, p), rope(k, p')> depends on p - p' only."""
    b, n, d = x.shape
    per_axis = d // 3
    freqs = 10000.0 ** (-torch.arange(0, per_axis, 2, device=x.device, dtype=x.dtype) / per_axis)  # [D/6]
    angles = pos[..., :, None].to(x.dtype) * freqs  # [B, N, 3, D/6]
    cos, sin = angles.cos(), angles.sin()
    pairs = x.reshape(b, n, 3, per_axis // 2, 2)
    even, odd = pairs[..., 0], pairs[..., 1]
    return torch.stack([even * cos - odd * sin, even * sin + odd * cos], dim=-1).reshape(b, n, d)


class AttentionLayer(nn.Module):
    """Multi-head attention of queries to a context, then a feed-forward net, post-norm (3DFA).
    With positions, 3D RoPE is applied to the full-width q and k before the head split. With a
    condition [B, D], AdaLN scales and shifts the queries first."""

    def __init__(self, dim: int, heads: int, adaln: bool = False):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim) for _ in range(4))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim)) if adaln else None

    def forward(self, x, context, x_pos=None, context_pos=None, context_mask=None, cond=None, values=None):
        """``x`` attends to ``context`` (keys; and values, unless ``values`` [B, M, D] is given)."""
        query = x
        if self.adaln is not None:
            scale, shift = self.adaln(cond)[:, None].chunk(2, dim=-1)
            query = x * (1 + scale) + shift
        q, k, v = self.q(query), self.k(context), self.v(context if values is None else values)
        if x_pos is not None:
            q, k = rope_3d(q, x_pos), rope_3d(k, context_pos)
        b, n, d = q.shape
        split = lambda t: t.reshape(b, t.shape[1], self.heads, d // self.heads).transpose(1, 2)  # noqa: E731
        mask = None if context_mask is None else context_mask[:, None, None, :]
        attended = nn.functional.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
        x = self.norm1(x + self.out(attended.transpose(1, 2).reshape(b, n, d)))
        return self.norm2(x + self.ffn(x))


def density_sample(features: torch.Tensor, valid: torch.Tensor, count: int, neighbours: int) -> torch.Tensor:
    """Indices [B, count] of the tokens sparsest in feature space (3DFA): the largest mean
    distance to their ``neighbours`` nearest valid tokens; invalid tokens come last. Deterministic
    (ties broken by index)."""
    with torch.no_grad():
        dist = torch.cdist(features.float(), features.float())  # [B, N, N]
        dist = dist.masked_fill(~valid[:, None, :], float("inf"))
        dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        k = min(neighbours, features.shape[1] - 1)
        nearest = dist.topk(k, dim=-1, largest=False).values
        density = nearest.masked_fill(~torch.isfinite(nearest), 0.0).mean(-1)
        density = density.masked_fill(~valid, -1.0)
        order = torch.sort(-density, dim=1, stable=True).indices
    return order[:, :count]


def sinusoids(x: torch.Tensor, dim: int) -> torch.Tensor:
    """[...] values in about [-1, 1] -> [..., dim]: sin and cos of 1000 x times frequencies
    10000^(-i / (dim / 2)). Embeds the flow time (x = t) and the velocity components."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    angles = 1000 * x[..., None].float() * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)
