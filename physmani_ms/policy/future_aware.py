"""PhysMani's future-aware module (paper Sec. 3.3 Eqs. 6-8, Appendix A.2; PhysMani-3DDA's
``foresight_diffuser_actor_v6.py``): dynamics tokens for the scene tokens.

For each scene token at p, its K nearest Gaussians g^k (indices found without gradient; those
farther than ``radius`` are masked) give offsets dP = p - g^k [B, N, K, 3] and their six velocity
components D [B, N, K, 6] ([v_x, v_y, v_z, w_z, w_y, w_x]). Two MLPs embed them to D channels:
the velocities through tanh(v) * 1000 and a sinusoid per component (as PhysMani's code), the
offsets directly. A learnable query token L (shared by all scene tokens) attends to the K
neighbours in 3 blocks, with keys = offset + velocity embeddings and values = velocity
embeddings; the result is added to the scene tokens.

Ablations (Table 4): ``use_velocity=False`` keeps the offsets only (keys and values from them);
``use_query=False`` replaces L by self-attention within the neighbourhood, mean-pooled.
"""

from __future__ import annotations

import torch
from torch import nn

from physmani_ms.policy.layers import AttentionLayer, sinusoids


def velocity_sinusoids(components: torch.Tensor, dim: int) -> torch.Tensor:
    """[..., 6] -> [..., 6 * (dim // 6)]: tanh(v) * 1000 through dim / 6 sinusoid channels per
    component (PhysMani's code)."""
    return sinusoids(torch.tanh(components.float()), dim // 6).flatten(-2)


class FutureAwareModule(nn.Module):
    def __init__(self, dim: int, heads: int, neighbours: int, radius: float, blocks: int = 3,
                 use_velocity: bool = True, use_query: bool = True):
        super().__init__()
        self.dim, self.neighbours, self.radius = dim, neighbours, radius
        self.use_velocity, self.use_query = use_velocity, use_query
        # an ablation builds only what it uses: DDP refuses parameters without gradients
        self.velocity_mlp = nn.Sequential(nn.Linear(6 * (dim // 6), dim), nn.GELU(), nn.Linear(dim, dim)) \
            if use_velocity else None
        self.offset_mlp = nn.Sequential(nn.Linear(3, dim), nn.GELU(), nn.Linear(dim, dim))
        self.query = nn.Parameter(nn.init.trunc_normal_(torch.empty(1, 1, dim), std=0.02)) if use_query else None
        self.blocks = nn.ModuleList(AttentionLayer(dim, heads) for _ in range(blocks))

    def forward(self, token_pos: torch.Tensor, gaussians: torch.Tensor, components: torch.Tensor) -> torch.Tensor:
        """Scene token positions [B, N, 3], Gaussian centres [B, M, 3] and their components
        [B, M, 6] -> dynamics tokens [B, N, D] (zero where no Gaussian is within ``radius``)."""
        b, n, _ = token_pos.shape
        k = min(self.neighbours, gaussians.shape[1])
        with torch.no_grad():
            dist, index = torch.cdist(token_pos.float(), gaussians.float()).topk(k, dim=-1, largest=False)
        near = dist < self.radius  # [B, N, K]
        gather = lambda t: torch.gather(t[:, None].expand(-1, n, -1, -1), 2,  # noqa: E731
                                        index[..., None].expand(-1, -1, -1, t.shape[-1]))
        offsets = token_pos[:, :, None] - gather(gaussians)  # [B, N, K, 3]
        offset_tokens = self.offset_mlp(offsets)
        if self.use_velocity:
            values = self.velocity_mlp(velocity_sinusoids(gather(components), self.dim))
            keys = offset_tokens + values
        else:
            keys = values = offset_tokens
        keys, values = keys.reshape(b * n, k, -1), values.reshape(b * n, k, -1)
        mask = near.reshape(b * n, k)
        has_any = mask.any(-1)
        mask = mask | ~has_any[:, None]  # a token with no neighbour attends to all, then is zeroed
        if self.use_query:
            out = self.query.expand(b * n, -1, -1)
            for block in self.blocks:
                out = block(out, keys, context_mask=mask, values=values)
            out = out[:, 0]
        else:
            out = values
            for block in self.blocks:
                out = block(out, keys, context_mask=mask, values=out)
            out = (out * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
        return (out * has_any[:, None]).reshape(b, n, -1)
