"""``freegave-online``: FreeGave as the paper evaluates it against PhysMani (Sec. 4, Table 2).

FreeGave keeps canonical Gaussians, a deformation network and the velocity field, and fits the
velocity field with the deformation's help. Run online, every update refits them on the current
frame and the ``window - 1`` frames before it, within PhysMani's iteration budget (T + T'):

- the Gaussians at an observed time t_k sit at ``g_0 + d(g_0, t_k)``, where ``d`` is
  :class:`DeformationField` (PE(g_0), PE(t) -> offset in metres; starts near zero);
- each iteration renders one frame of the window (the current one every other iteration) and
  adds FreeGave's deformation-aided velocity term: ``f_vel`` integrated by RK2 from the
  deformed positions at the window's previous frame to the current one must land on the
  deformed positions there (mean squared distance, weight ``velocity_weight`` per m^2; the
  deformation is the fixed target of this term);
- canonical Gaussians, deformation and ``f_vel`` are optimised together; ``f_vel`` is FreeGave's,
  without PhysMani's static slot.

Forecasts integrate ``f_vel`` from the deformed positions at the current time, as in FreeGave.
The canonical stage, presets, rollback and outputs are :class:`WorldModel`'s.
"""

from __future__ import annotations

from collections import deque

import torch
from torch import nn

from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.config_overrides import apply_overrides
from physmani_ms.world_model.config import PAPER_UPDATE, WorldModelConfig
from physmani_ms.world_model.forecast import Forecast
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.velocity_field import positional_encoding


class DeformationField(nn.Module):
    """d(g_0, t): canonical positions [N, 3] and a time (s) -> offsets [N, 3] (m). Time enters
    in units of ``time_unit`` (s), so that the frames of a short window get distinct encodings."""

    def __init__(self, position_freqs: int = 8, time_freqs: int = 3, width: int = 128, layers: int = 4,
                 time_unit: float = 0.2):
        super().__init__()
        self.position_freqs, self.time_freqs, self.time_unit = position_freqs, time_freqs, time_unit
        d_in = 3 + 6 * position_freqs + 1 + 2 * time_freqs
        mods, d = [], d_in
        for _ in range(layers):
            mods += [nn.Linear(d, width), nn.ReLU()]
            d = width
        mods.append(nn.Linear(d, 3))
        self.mlp = nn.Sequential(*mods)
        with torch.no_grad():  # starts near zero, not at it, so that every layer gets gradients
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, g0: torch.Tensor, t: float) -> torch.Tensor:
        tt = torch.full((len(g0), 1), float(t) / self.time_unit, dtype=g0.dtype, device=g0.device)
        enc = torch.cat([positional_encoding(g0, self.position_freqs), positional_encoding(tt, self.time_freqs)], -1)
        return self.mlp(enc)


class FreeGaveOnline(WorldModel):
    """The online FreeGave baseline; same API as :class:`WorldModel`."""

    def __init__(self, config: WorldModelConfig | None = None, window: int = 4, velocity_weight: float = 100.0,
                 lr_deformation: float = 5e-3, device: str | torch.device | None = None):
        config = config or WorldModelConfig()
        # FreeGave as published: none of ours' additions (PAPER_UPDATE), and no known poses.
        super().__init__(apply_overrides(config, {**PAPER_UPDATE, "velocity.static_slot": False, "known_poses": False}),
                         device)
        self.window, self.velocity_weight = window, velocity_weight
        self.deformation = DeformationField(self.config.velocity.position_freqs, self.config.velocity.time_freqs,
                                            self.config.velocity.width).to(self.device)
        self.lr_deformation = lr_deformation
        self.frames: deque[tuple[float, RGBDFrame]] = deque(maxlen=window)

    def fit_canonical(self, frame: RGBDFrame, known_poses=None) -> float:
        loss = super().fit_canonical(frame, known_poses)
        self.frames.clear()
        self.frames.append((0.0, self.prepare(frame)))
        self._joint_optimizer = torch.optim.Adam([
            {"params": self.deformation.parameters(), "lr": self.lr_deformation},
            {"params": self.field.parameters(), "lr": self.config.update.lr_velocity},
        ])
        return loss

    def _stateful(self) -> list:
        return [*super()._stateful(), self.deformation, self._joint_optimizer]

    def _deformed(self, t: float) -> torch.Tensor:
        return self.gaussians.means + self.deformation(self.canonical_means, t)

    def _commit(self, frame: RGBDFrame, t: float) -> None:
        super()._commit(frame, t)
        self.frames.append((t, frame))

    def _optimise(self, frame: RGBDFrame, t: float, losses: list[float], carried, seen, held=None) -> str | None:
        """FreeGave's joint step over the window; it has no known poses (``carried``), no point
        term (``seen``) and holds no still bodies (``held``)."""
        cfg = self.config.update
        window = [*self.frames, (t, frame)]
        views = torch.arange(len(frame.viewmats), device=self.device)
        (t_prev, _), (t_now, _) = window[-2], window[-1]
        optimizers = [self._joint_optimizer, self._refine_optimizer]
        for it in range(cfg.velocity_iters + cfg.refine_iters):
            with torch.no_grad():  # the deformation teaches f_vel, not the other way round
                target = self._deformed(t_now)
            end, quats = self._integrate(self._deformed(t_prev), self.gaussians.quats, t_prev, t_now)
            if it % 2 == 0:  # the current frame, through the velocity field
                loss = self._loss(frame, self._views(views, it), end, quats)
            else:  # a frame of the window, through the deformation
                t_k, frame_k = window[int(torch.randint(len(window), (1,), generator=self.generator))]
                loss = self._loss(frame_k, self._views(views, it), self._deformed(t_k))
            loss = loss + self.velocity_weight * ((end - target) ** 2).sum(-1).mean()
            if reason := self._step(loss, optimizers, losses):
                return reason
        return None

    @torch.no_grad()
    def current(self) -> Forecast:
        return Forecast(self.time, self._deformed(self.time).detach().clone(), self.gaussians.quats.detach().clone())

    @torch.no_grad()
    def velocity_components(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.current().means, self.field(self.canonical_means, self.time)
