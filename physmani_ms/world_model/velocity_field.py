"""The divergence-free Gaussian velocity field ``f_vel`` (paper Eq. 1-2, after FreeGave).

Each Gaussian carries six basic velocity components ``V_t = [v_x, v_y, v_z, w_z, w_y, w_x]``
(m/s and rad/s), predicted from its *canonical* position ``g_0`` and the time ``t``:

    V_t = sum_k code_k(g_0) * W_k(t),   code = f_code(PE(g_0)) in the simplex over K + 1 slots,
                                        W = [f_weight(PE(t)) reshaped to (K, 6); a zero row]

The last slot is PhysMani's static slot: a Gaussian whose code sits there does not move. The
velocity at the Gaussian's *current* position ``g_t`` is ``v = V_t . B(g_t)`` with the basis

    B(g) = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [-g_y, g_x, 0], [g_z, 0, -g_x], [0, -g_z, g_y]]  (6 x 3)

i.e. three translations and the rotations about z, y and x through the origin. Every basis field
is divergence-free, so ``v`` is too, and its Jacobian with respect to position is the constant
skew matrix of ``w = (w_x, w_y, w_z)`` (:func:`velocity_jacobian`).

Shapes: positions [N, 3] (world frame, metres), time a float or [N] (seconds), V [N, 6].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


def positional_encoding(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """[..., D] -> [..., D + 2 * D * num_freqs]: x, then sin and cos of 2^k * pi * x."""
    freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * torch.pi
    angles = x[..., None, :] * freqs[:, None]  # [..., F, D]
    return torch.cat([x, torch.sin(angles).flatten(-2), torch.cos(angles).flatten(-2)], dim=-1)


def velocity(components: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """v = V . B(g): components [N, 6] and positions [N, 3] -> velocities [N, 3], written as
    the rigid motion it is, ``u + w x g`` with ``u = (v_x, v_y, v_z)`` and ``w = (w_x, w_y, w_z)``
    (one cross product instead of the [N, 6, 3] basis)."""
    return components[:, :3] + torch.linalg.cross(components[:, [5, 4, 3]], g, dim=-1)


def velocity_jacobian(components: torch.Tensor) -> torch.Tensor:
    """dv/dg in closed form: [N, 6] -> [N, 3, 3], the skew matrix of (w_x, w_y, w_z)."""
    wz, wy, wx = components[:, 3], components[:, 4], components[:, 5]
    zero = torch.zeros_like(wz)
    return torch.stack([
        torch.stack([zero, -wz, wy], -1),
        torch.stack([wz, zero, -wx], -1),
        torch.stack([-wy, wx, zero], -1),
    ], dim=-2)


@dataclass
class VelocityFieldConfig:
    """Sizes of ``f_vel``; the defaults are FreeGave's / the paper's."""

    position_freqs: int = 8  # 3 + 3*2*8 = 51 inputs to f_code
    time_freqs: int = 3  # 1 + 2*3 = 7 inputs to f_weight
    width: int = 128
    code_layers: int = 4
    weight_layers: int = 5
    num_codes: int = 16  # K dynamic slots (plus one static slot)
    head_width: int = 64
    static_slot: bool = True  # PhysMani's zero-velocity slot; FreeGave has none


class VelocityField(nn.Module):
    """``f_vel``: canonical positions [N, 3] and a time -> basic velocity components [N, 6]."""

    def __init__(self, config: VelocityFieldConfig | None = None):
        super().__init__()
        self.config = cfg = config or VelocityFieldConfig()
        d_pos = 3 + 6 * cfg.position_freqs
        self.code_in = nn.Linear(d_pos, cfg.width)
        # Layers after the first; the one after the middle also sees the input again (skip).
        self.skip_at = cfg.code_layers // 2
        self.code_hidden = nn.ModuleList(
            nn.Linear(cfg.width + (d_pos if i == self.skip_at else 0), cfg.width) for i in range(1, cfg.code_layers)
        )
        self.code_out = nn.Linear(cfg.width, cfg.num_codes)
        self.code_head = nn.Sequential(
            nn.Linear(cfg.num_codes, cfg.head_width), nn.ReLU(),
            nn.Linear(cfg.head_width, cfg.head_width), nn.ReLU(),
            nn.Linear(cfg.head_width, cfg.num_codes + int(cfg.static_slot)),
        )
        d_time = 1 + 2 * cfg.time_freqs
        layers, d = [], d_time
        for _ in range(cfg.weight_layers):
            layers += [nn.Linear(d, cfg.width), nn.SiLU()]
            d = cfg.width
        layers.append(nn.Linear(d, 6 * cfg.num_codes))
        self.weight_mlp = nn.Sequential(*layers)

    def codes(self, g0: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
        """[N, 3] canonical positions -> [N, K (+ 1)] slot weights (softmax; last slot static),
        with ``offsets`` [N, K (+ 1)] added to the logits if given (:class:`LabelCodes`)."""
        logits = self.codes_logits(g0)
        return torch.softmax(logits if offsets is None else logits + offsets, dim=-1)

    def codes_logits(self, g0: torch.Tensor) -> torch.Tensor:
        """[N, 3] canonical positions -> [N, K (+ 1)] ``f_code``'s logits, before the softmax."""
        enc = positional_encoding(g0, self.config.position_freqs)
        h = torch.relu(self.code_in(enc))
        for i, layer in enumerate(self.code_hidden, start=1):
            h = torch.relu(layer(torch.cat([h, enc], -1) if i == self.skip_at else h))
        return self.code_head(self.code_out(h))

    def weights(self, t: float | torch.Tensor) -> torch.Tensor:
        """Time (s; a float or 0-d tensor, or [M] times) -> [K (+ 1), 6] per-slot velocity
        components (or [M, K (+ 1), 6], one MLP call for all M); the static slot's row is zero."""
        t = torch.as_tensor(t, dtype=self.code_in.weight.dtype, device=self.code_in.weight.device)
        w = self.weight_mlp(positional_encoding(t.reshape(-1, 1), self.config.time_freqs)).reshape(-1, self.config.num_codes, 6)
        if self.config.static_slot:
            w = torch.cat([w, torch.zeros_like(w[:, :1])], dim=1)
        return w if t.dim() else w[0]

    def from_codes(self, codes: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
        """V_t [N, 6] (or [M, N, 6] for [M] times) from slot weights ``codes`` [N, K (+ 1)] (see
        :meth:`codes`), which depend on g_0 only: an integration over several times computes them once."""
        return codes @ self.weights(t)

    def forward(self, g0: torch.Tensor, t: float | torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
        """Basic velocity components V_t [N, 6] of Gaussians with canonical positions ``g0``."""
        return self.from_codes(self.codes(g0, offsets), t)


class LabelCodes(nn.Module):
    """Learned code logits per segmentation id, shared by the Gaussians of that id: ``forward()``
    is [N, K (+ 1)], each Gaussian's row of its label's logits (zero at the start), added to
    ``f_code``'s logits, so that one body's Gaussians can pick their slots together. The rows are
    gathered by ``index_select``, whose CPU backward sums a label's gradient in a fixed order
    (:func:`losses.point_loss` says why)."""

    def __init__(self, labels: torch.Tensor, slots: int):
        super().__init__()
        ids, index = torch.unique(labels, return_inverse=True)
        self.register_buffer("index", index)
        self.logits = nn.Parameter(torch.zeros(len(ids), slots, device=labels.device))

    def forward(self) -> torch.Tensor:
        return self.logits.index_select(0, self.index)
