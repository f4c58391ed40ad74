"""The action heads over the policy trunk: how a clean action becomes a training input and a
target, and how inference turns noise back into an action. They hold no parameters; the trunk's
:meth:`~physmani_ms.policy.model.ActionPolicy.predict` is the network both call.

Actions x are [B, J, 9]: J waypoints, each normalised xyz (workspace to [-1, 1]), then the 6D
rotation. Each head draws its training noise on the CPU generator (``draw``, so that a run is
reproducible on any device and a batch split over ranks gets the rows of one draw), and gives
the trunk a per-sample ``time`` [B], shared by a sample's waypoints: the value :func:`~physmani_ms.policy.layers.sinusoids`
embeds (which multiplies it by 1000).

- :class:`RectifiedFlow` (``head="flow"``, 3D FlowMatch Actor): x_t = (1 - t) x_0 + t eps,
  t ~ sigmoid(N(0, s)); the trunk predicts the velocity eps - x_0; inference integrates from
  x_1 = eps to t = 0 in ``flow_steps`` Euler steps. ``time`` is t.
- :class:`DDPM` (``head="ddpm"``, 3D Diffuser Actor): diffusers' ``DDPMScheduler`` as 3DDA's
  ``diffuser_actor.py`` configures it: ``diffusion_steps`` (100) training steps, betas
  ``scaled_linear`` (1e-4 to 0.02) for the position and ``squaredcos_cap_v2`` for the rotation,
  epsilon prediction, steps k drawn uniformly in [0, T); inference runs every step k = T-1..0
  with the ``fixed_small`` posterior variance and x_0 clipped to [-1, 1]. ``time`` is k / 1000,
  so that the embedding is 3DDA's sinusoid of the integer step.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

Predict = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(x_t [B, J, 9], time [B]) -> the trunk's output [B, J, 9] (flow: velocity; ddpm: noise)."""

POSITION = slice(0, 3)
ROTATION = slice(3, 9)


Generators = torch.Generator | list[torch.Generator] | None
"""Where a head's noise is drawn: one CPU generator, or one per sample (row b's noise from
``generators[b]`` alone, so that a sample's draws do not depend on the rest of its batch)."""


def randn(shape: tuple[int, ...], generator: Generators) -> torch.Tensor:
    """Standard normal noise of ``shape`` [B, ...] on the CPU, from ``generator`` (see :data:`Generators`)."""
    if isinstance(generator, list):
        if len(generator) != shape[0]:
            raise ValueError(f"{len(generator)} generators for {shape[0]} samples; allowed: one per sample")
        return torch.cat([torch.randn((1, *shape[1:]), generator=g) for g in generator])
    return torch.randn(shape, generator=generator)


def _per_sample(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Per-sample ``values`` [B, ...] broadcast over the waypoints of ``like`` [B, J, 9]."""
    return values.reshape(values.shape[0], *[1] * (like.ndim - values.ndim), *values.shape[1:])


class RectifiedFlow:
    def __init__(self, steps: int, time_logit_std: float):
        self.steps, self.time_logit_std = steps, time_logit_std

    def draw(self, shape: tuple[int, ...], generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        """The training noise of actions of ``shape`` [B, J, 9] (CPU tensors, leading dim B):
        flow times [B] and eps."""
        return dict(t=torch.sigmoid(torch.randn(shape[0], generator=generator) * self.time_logit_std),
                    eps=torch.randn(shape, generator=generator))

    def noisy(self, x0: torch.Tensor, noise: dict[str, torch.Tensor]):
        """(x_t, time, target) for clean actions ``x0`` [B, J, 9] and :meth:`draw`'s ``noise``."""
        t, eps = noise["t"].to(x0.device), noise["eps"].to(x0.device)
        tt = _per_sample(t, x0)
        return (1 - tt) * x0 + tt * eps, t, eps - x0

    def sample(self, predict: Predict, shape: tuple[int, ...], device, generator: Generators):
        """Actions of ``shape`` [B, J, 9] from noise drawn on ``generator``."""
        x = randn(shape, generator).to(device)
        for i in range(self.steps):
            t = torch.full((shape[0],), 1 - i / self.steps, device=device)
            x = x - predict(x, t) / self.steps
        return x


def scaled_linear_betas(steps: int, start: float = 1e-4, end: float = 0.02) -> torch.Tensor:
    return torch.linspace(start ** 0.5, end ** 0.5, steps, dtype=torch.float64) ** 2


def squaredcos_betas(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The cosine schedule (Nichol & Dhariwal): alpha_bar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2."""
    alpha_bar = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return torch.tensor([min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta) for i in range(steps)],
                        dtype=torch.float64)


class DDPM:
    def __init__(self, steps: int):
        self.steps = steps
        betas = torch.empty(steps, 9, dtype=torch.float64)
        betas[:, POSITION] = scaled_linear_betas(steps)[:, None]
        betas[:, ROTATION] = squaredcos_betas(steps)[:, None]
        self.betas = betas.float()  # [T, 9]: per step, per action dimension
        self.alphas_cumprod = torch.cumprod(1 - betas, dim=0).float()

    def _time(self, k: torch.Tensor) -> torch.Tensor:
        return k.float() / 1000

    def draw(self, shape: tuple[int, ...], generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        """The training noise of actions of ``shape`` [B, J, 9]: steps k [B] and eps."""
        return dict(k=torch.randint(0, self.steps, (shape[0],), generator=generator),
                    eps=torch.randn(shape, generator=generator))

    def noisy(self, x0: torch.Tensor, noise: dict[str, torch.Tensor]):
        k, eps = noise["k"], noise["eps"].to(x0.device)
        abar = _per_sample(self.alphas_cumprod[k].to(x0.device), x0)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * eps, self._time(k).to(x0.device), eps

    def sample(self, predict: Predict, shape: tuple[int, ...], device, generator: Generators):
        """Actions of ``shape`` [B, ..., 9] (the schedules are per last dimension)."""
        x = randn(shape, generator).to(device)
        abars = self.alphas_cumprod.to(device)
        for k in range(self.steps - 1, -1, -1):
            eps = predict(x, self._time(torch.full((shape[0],), k)).to(device))
            abar = abars[k]
            abar_prev = abars[k - 1] if k > 0 else torch.ones_like(abar)
            alpha, beta = abar / abar_prev, 1 - abar / abar_prev
            x0 = ((x - (1 - abar).sqrt() * eps) / abar.sqrt()).clamp(-1, 1)
            x = (abar_prev.sqrt() * beta * x0 + alpha.sqrt() * (1 - abar_prev) * x) / (1 - abar)
            if k > 0:
                variance = ((1 - abar_prev) / (1 - abar) * beta).clamp_min(1e-20)
                x = x + variance.sqrt() * randn(shape, generator).to(device)
        return x


def make_head(config) -> RectifiedFlow | DDPM:
    """The head a :class:`~physmani_ms.policy.config.PolicyConfig` names."""
    if config.head == "ddpm":
        return DDPM(config.diffusion_steps)
    return RectifiedFlow(config.flow_steps, config.time_logit_std)
