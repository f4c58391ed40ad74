"""Advancing Gaussians through the velocity field: FreeGave's interleaved RK2 midpoint step.

For a step of ``dt`` from time ``t`` (positions ``g`` [N, 3], rotations ``q`` [N, 4] wxyz, and
``V(t)`` [N, 6] basic velocity components, see ``velocity_field``):

    v1    = V(t) . B(g)
    g_mid = g + dt/2 * v1
    g'    = g + dt * V(t + dt/2) . B(g_mid)
    q'    = exp(dt * J(t + dt/2)) q

where J is the (spatially constant, skew) Jacobian of v, i.e. the angular velocity
w = (w_x, w_y, w_z) of ``V(t + dt/2)``; the exponential is applied as the quaternion of the
rotation by |w| dt about w. Positions are second-order accurate in dt, rotations exact for a
constant angular velocity.
"""

from __future__ import annotations

from typing import Callable

import torch

from physmani_ms.rotations import quat_multiply
from physmani_ms.world_model.velocity_field import velocity

Components = Callable[[float], torch.Tensor]


def rotation_quat(omega: torch.Tensor, dt: float) -> torch.Tensor:
    """wxyz quaternion [N, 4] of the rotation by |omega| dt about omega ([N, 3], rad/s)."""
    angle = torch.linalg.norm(omega, dim=-1, keepdim=True) * dt
    half = 0.5 * angle
    # sin(half) / |omega| written as dt/2 * sinc(half / pi) keeps it smooth at omega = 0.
    axis_scale = 0.5 * dt * torch.sinc(half / torch.pi)
    return torch.cat([torch.cos(half), omega * axis_scale], dim=-1)


def angular_velocity(components: torch.Tensor) -> torch.Tensor:
    """(w_x, w_y, w_z) [N, 3] from components [N, 6] = [v_x, v_y, v_z, w_z, w_y, w_x]."""
    return components[:, [5, 4, 3]]


def rk2_times(t0, t1, steps: int) -> list:
    """The 2 * ``steps`` times at which :func:`integrate` reads the velocity components, in the
    order it reads them: ``t0 + k dt`` and ``t0 + (k + 1/2) dt`` for k = 0 ... steps - 1, with
    ``dt = (t1 - t0) / steps`` (floats or 0-d tensors, as ``t0`` and ``t1`` are)."""
    dt = (t1 - t0) / steps
    return [t0 + (k + half) * dt for k in range(steps) for half in (0.0, 0.5)]


def rk2_step(v_start: torch.Tensor, v_mid: torch.Tensor, g: torch.Tensor, q: torch.Tensor | None, dt
             ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One interleaved midpoint step of ``dt``, given the components [N, 6] at its start and
    its midpoint; returns (g', q'). Positions do not depend on rotations, so ``q=None`` advances
    the positions alone (q' is None)."""
    g_mid = g + 0.5 * dt * velocity(v_start, g)
    g_next = g + dt * velocity(v_mid, g_mid)
    if q is None:
        return g_next, None
    q_next = quat_multiply(rotation_quat(angular_velocity(v_mid), dt), q)
    return g_next, torch.nn.functional.normalize(q_next, dim=-1)


def integrate(components: Components | torch.Tensor, g: torch.Tensor, q: torch.Tensor | None, t0, t1,
              steps: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``steps`` equal RK2 steps from ``t0`` to ``t1`` (floats or 0-d tensors, s; t1 < t0
    integrates backwards); positions alone with ``q=None``. ``components`` is a function of time
    -> [N, 6], or its values at :func:`rk2_times` stacked [2 * steps, N, 6] (so that ``f_vel``'s
    time MLP runs once for all of them, :meth:`VelocityField.from_codes`)."""
    values = components if isinstance(components, torch.Tensor) else [components(t) for t in rk2_times(t0, t1, steps)]
    dt = (t1 - t0) / steps
    for k in range(steps):
        g, q = rk2_step(values[2 * k], values[2 * k + 1], g, q, dt)
    return g, q
