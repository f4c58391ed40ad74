"""The closed-form motion laws against finite differences and their geometric definitions."""

import math

import pytest
import torch

from physmani_ms.tasks.motion import CIRCULAR, LINEAR, PlanarMotion, sample_planar_motion


def _law(pattern, amplitude=0.1, speed=0.2, heading=0.3, direction=1.0, phase=0.0, accel=2.0):
    t = lambda x: torch.tensor([float(x)], dtype=torch.float64)  # noqa: E731
    return PlanarMotion(t(pattern), t(amplitude), t(speed), t(heading), t(direction), t(phase), t(accel))


def _sample_path(law, seconds=6.0, dt=1e-3):
    """Positions/velocities [N, 2] of a single-env law at N times (broadcast over time)."""
    ts = torch.arange(0, seconds, dt, dtype=torch.float64)
    pos, vel = law.state(ts)
    return ts, pos, vel


@pytest.mark.parametrize("pattern", [LINEAR, CIRCULAR])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_velocity_is_the_derivative_of_position(pattern, direction):
    law = _law(pattern, direction=direction, phase=0.37)
    ts, pos, vel = _sample_path(law)
    fd = (pos[2:] - pos[:-2]) / (ts[2] - ts[0])
    assert torch.allclose(fd, vel[1:-1], atol=2e-3)


def test_linear_stays_on_its_axis_within_amplitude_and_limits():
    law = _law(LINEAR, amplitude=0.12, speed=0.25, heading=1.1, accel=2.0)
    ts, pos, vel = _sample_path(law)
    axis = torch.tensor([math.cos(1.1), math.sin(1.1)], dtype=torch.float64)
    cross = pos[:, 0] * axis[1] - pos[:, 1] * axis[0]
    assert cross.abs().max() < 1e-9  # back-and-forth on one line
    along = pos @ axis
    assert along.max() == pytest.approx(0.12, abs=1e-4) and along.min() == pytest.approx(-0.12, abs=1e-4)
    speed = torch.linalg.norm(vel, dim=1)
    assert speed.max() == pytest.approx(0.25, rel=1e-6)
    accel = torch.linalg.norm(vel[1:] - vel[:-1], dim=1) / (ts[1] - ts[0])
    assert accel.max() <= 2.0 * (1 + 1e-6)  # bounded turnarounds, no jumps
    # One period is two full strokes (4 A), run at speed v except for the two turnarounds,
    # which take 2 v / a each: T = (4 A - 2 v^2 / a) / v + 4 v / a.
    period = float(law.period()[0])
    assert period == pytest.approx((4 * 0.12 - 2 * 0.25**2 / 2.0) / 0.25 + 4 * 0.25 / 2.0)
    ts, pos, _ = _sample_path(law, seconds=period, dt=period / 20000)
    path = torch.linalg.norm(pos[1:] - pos[:-1], dim=1).sum()
    assert path == pytest.approx(4 * 0.12, rel=1e-3)


def test_circular_is_a_constant_speed_circle_in_the_given_direction():
    for direction in (1.0, -1.0):
        law = _law(CIRCULAR, amplitude=0.1, speed=0.3, direction=direction)
        ts, pos, vel = _sample_path(law, seconds=2.0)
        assert torch.allclose(torch.linalg.norm(pos, dim=1), torch.full((len(ts),), 0.1, dtype=torch.float64))
        assert torch.allclose(torch.linalg.norm(vel, dim=1), torch.full((len(ts),), 0.3, dtype=torch.float64))
        spin = pos[:, 0] * vel[:, 1] - pos[:, 1] * vel[:, 0]  # z of r x v
        assert (torch.sign(spin) == direction).all()


def test_law_is_periodic():
    for pattern in (LINEAR, CIRCULAR):
        law = _law(pattern, phase=0.2)
        period = law.period()
        for t in (0.0, 0.7, 3.1):
            p0, v0 = law.state(torch.tensor([t], dtype=torch.float64))
            p1, v1 = law.state(torch.tensor([t], dtype=torch.float64) + period)
            assert torch.allclose(p0, p1, atol=1e-9) and torch.allclose(v0, v1, atol=1e-9)


def test_sampling_respects_ranges_and_scales_speed_only():
    torch.manual_seed(0)
    normal = sample_planar_motion(256, patterns=("linear", "circular"), amplitude_range=(0.08, 0.14),
                                  speed_range=(0.06, 0.12), speed_scale=1.0, accel=2.0)
    torch.manual_seed(0)
    high = sample_planar_motion(256, patterns=("linear", "circular"), amplitude_range=(0.08, 0.14),
                                speed_range=(0.06, 0.12), speed_scale=2.5, accel=2.0)
    assert ((normal.speed >= 0.06) & (normal.speed <= 0.12)).all()
    assert torch.allclose(high.speed, 2.5 * normal.speed)
    for field in ("pattern", "heading", "direction", "amplitude"):
        assert torch.equal(getattr(high, field), getattr(normal, field)), field
    assert set(normal.pattern.tolist()) == {LINEAR, CIRCULAR}
    assert set(normal.direction.tolist()) == {-1.0, 1.0}
    packed = PlanarMotion.from_tensor(normal.to_tensor())
    assert torch.equal(packed.to_tensor(), normal.to_tensor())
