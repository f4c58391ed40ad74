"""Motion laws of PhysMani-Bench's moving fixtures: batched and closed-form, in joint space.

A moving fixture is a fixed-root articulation whose joints follow the law given here: the two
prismatic joints (x, y in the fixture's base frame) of a planar fixture follow a
:class:`PlanarMotion`; the revolute joint (yaw about the base's z axis) of a rotating fixture
follows a :class:`RotaryMotion`. The same law gives the drive targets, the velocity
feed-forward, and what a privileged expert may read to predict the target.

Conventions
- Units: metres, seconds, radians. Positions are joint coordinates (x, y) of the carrier in the
  fixture's base frame, whose origin is the centre of the motion.
- Shapes: every parameter is a ``[B]`` tensor (one law per env). Times ``t`` of shape ``[..., B]``
  (or anything broadcastable to it) give positions and velocities of shape ``[..., B, 2]``, so
  several instants are evaluated in one call. No per-env Python loops.
- Patterns:
  - ``LINEAR``: back-and-forth along the unit axis at angle ``heading`` with amplitude ``amplitude``
    (positions in [-A, A]) at constant speed ``speed``, with turnarounds at constant
    deceleration ``accel`` (a trapezoidal velocity profile). Travelled path length is
    ``speed * T`` minus ``speed**2 / accel`` per turnaround.
  - ``CIRCULAR``: a circle of radius ``amplitude`` at constant speed, starting at angle
    ``heading``.
- ``direction`` (+1/-1) runs the law forwards or backwards in time (counter-clockwise/clockwise
  for circles); ``phase`` (s) is the start time offset into the law.
- Rotary: yaw(t) = ``start_angle + direction * angular_speed * t`` (rad, counter-clockwise seen
  from above for direction +1); positions and velocities have shape ``[..., B, 1]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

LINEAR = 0
CIRCULAR = 1
PATTERN_NAMES = {"linear": LINEAR, "circular": CIRCULAR}


class PackedLaw:
    """Pack/unpack a law's per-env [B] fields into one [B, F] tensor (for env state dicts)."""

    @classmethod
    def num_fields(cls) -> int:
        return len(fields(cls))

    def to_tensor(self) -> torch.Tensor:
        return torch.stack([getattr(self, f.name) for f in fields(self)], dim=-1)

    @classmethod
    def from_tensor(cls, packed: torch.Tensor):
        return cls(*packed.unbind(-1))


@dataclass
class PlanarMotion(PackedLaw):
    """Per-env parameters of a planar motion law; each field is a float tensor of shape [B]."""

    pattern: torch.Tensor
    amplitude: torch.Tensor
    speed: torch.Tensor
    heading: torch.Tensor
    direction: torch.Tensor
    phase: torch.Tensor
    accel: torch.Tensor

    def period(self) -> torch.Tensor:
        """[B] seconds per full cycle."""
        linear = 2 * self._cruise_length() / self.speed + 4 * self.speed / self.accel
        circular = 2 * math.pi * self.amplitude / self.speed
        return torch.where(self.pattern == LINEAR, linear, circular)

    def _cruise_length(self) -> torch.Tensor:
        return (2 * self.amplitude - self.speed**2 / self.accel).clamp_min(0.0)

    def state(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Position and velocity at times ``t`` ([..., B], seconds): two [..., B, 2] tensors."""
        t = torch.as_tensor(t, dtype=self.speed.dtype, device=self.speed.device)
        s = self.direction * t + self.phase
        lin_pos, lin_vel = self._linear(s)
        circ_pos, circ_vel = self._circular(s)
        is_linear = (self.pattern == LINEAR)[:, None]
        pos = torch.where(is_linear, lin_pos, circ_pos)
        vel = torch.where(is_linear, lin_vel, circ_vel) * self.direction[:, None]
        return pos, vel

    def position(self, t: torch.Tensor) -> torch.Tensor:
        return self.state(t)[0]

    def velocity(self, t: torch.Tensor) -> torch.Tensor:
        return self.state(t)[1]

    def _axis(self) -> torch.Tensor:
        return torch.stack([torch.cos(self.heading), torch.sin(self.heading)], dim=-1)

    def _linear(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trapezoidal back-and-forth, as a signed coordinate along the axis."""
        v, a, amp = self.speed, self.accel, self.amplitude
        cruise = self._cruise_length()
        t_cruise, t_turn = cruise / v, 2 * v / a
        half = t_cruise + t_turn
        u = torch.remainder(s, 2 * half)
        # First half: cruise +v from -A + v^2/2a, then turn at +A; second half mirrors it.
        sign = torch.where(u < half, torch.ones_like(u), -torch.ones_like(u))
        w = torch.where(u < half, u, u - half)
        start = -amp + v**2 / (2 * a)
        in_cruise = w < t_cruise
        tau = (w - t_cruise).clamp_min(0.0)
        x_cruise = start + v * w
        x_turn = start + cruise + v * tau - 0.5 * a * tau**2
        xd_cruise = v
        xd_turn = v - a * tau
        x = sign * torch.where(in_cruise, x_cruise, x_turn)
        xd = sign * torch.where(in_cruise, xd_cruise.expand_as(w), xd_turn)
        axis = self._axis()
        return x[..., None] * axis, xd[..., None] * axis

    def _circular(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        omega = self.speed / self.amplitude
        angle = self.heading + omega * s
        c, si = torch.cos(angle), torch.sin(angle)
        pos = self.amplitude[:, None] * torch.stack([c, si], dim=-1)
        vel = (self.amplitude * omega)[:, None] * torch.stack([-si, c], dim=-1)
        return pos, vel


def sample_planar_motion(
    n: int,
    *,
    patterns: tuple[str, ...],
    amplitude_range: tuple[float, float],
    speed_range: tuple[float, float],
    speed_scale: float,
    accel: float,
    device: torch.device | str = "cpu",
) -> PlanarMotion:
    """Draw ``n`` motion laws with the global torch RNG (seeded by ManiSkill per episode).

    Speed is ``speed_scale * U(speed_range)``: the High variants reuse the same draw at a larger
    scale, so for one seed High and Normal differ only in speed. For LINEAR the amplitude is
    raised where needed so that the turnaround fits (``speed**2 <= 2 * amplitude * accel``).
    """
    with torch.device(device):
        codes = torch.tensor([PATTERN_NAMES[p] for p in patterns], dtype=torch.float32)
        pattern = codes[torch.randint(len(patterns), (n,))]
        amplitude = torch.empty(n).uniform_(*amplitude_range)
        speed = torch.empty(n).uniform_(*speed_range) * speed_scale
        heading = torch.rand(n) * 2 * math.pi
        direction = torch.where(torch.rand(n) < 0.5, -1.0, 1.0)
        phase_frac = torch.rand(n)
        accel_t = torch.full((n,), float(accel))
        amplitude = torch.where(
            pattern == LINEAR, torch.maximum(amplitude, speed**2 / (2 * accel_t)), amplitude
        )
        motion = PlanarMotion(pattern, amplitude, speed, heading, direction, phase_frac, accel_t)
        motion.phase = phase_frac * motion.period()
        return motion


@dataclass
class RotaryMotion(PackedLaw):
    """Per-env constant-speed rotation; each field is a float tensor of shape [B]."""

    angular_speed: torch.Tensor  # rad/s, > 0
    direction: torch.Tensor  # +1 counter-clockwise, -1 clockwise (seen from above)
    start_angle: torch.Tensor  # rad

    def state(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Yaw and yaw rate at times ``t`` ([..., B], seconds): two [..., B, 1] tensors."""
        t = torch.as_tensor(t, dtype=self.angular_speed.dtype, device=self.angular_speed.device)
        rate = self.direction * self.angular_speed
        yaw = self.start_angle + rate * t
        return yaw[..., None], torch.broadcast_to(rate, yaw.shape)[..., None]

    def position(self, t: torch.Tensor) -> torch.Tensor:
        return self.state(t)[0]

    def velocity(self, t: torch.Tensor) -> torch.Tensor:
        return self.state(t)[1]


def sample_rotary_motion(
    n: int,
    *,
    speed_range: tuple[float, float],
    speed_scale: float,
    directions: tuple[float, ...] = (-1.0, 1.0),
    device: torch.device | str = "cpu",
) -> RotaryMotion:
    """Draw ``n`` rotations: angular speed ``speed_scale * U(speed_range)`` rad/s, a direction
    drawn from ``directions``, and a uniform start angle."""
    with torch.device(device):
        speed = torch.empty(n).uniform_(*speed_range) * speed_scale
        choices = torch.tensor(directions, dtype=torch.float32)
        direction = choices[torch.randint(len(directions), (n,))]
        start = torch.rand(n) * 2 * math.pi
        return RotaryMotion(speed, direction, start)
