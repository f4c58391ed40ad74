"""The extrapolation bounds against closed forms: a uniformly accelerated centroid, whose
extrapolation errors follow from c(t) = c0 + v t + a t^2 / 2 by hand; and the spin-blind pose
against scipy's rotations, composed from a known swing and twist."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model_eval.forecast_bounds import extrapolation_errors, without_spin

DT, FRAMES = 0.05, 40


def accelerated(c0, v, a):
    t = torch.arange(FRAMES, dtype=torch.float64)[:, None] * DT
    c0, v, a = (torch.tensor(x, dtype=torch.float64) for x in (c0, v, a))
    return c0 + v * t + 0.5 * a * t * t


def test_a_constant_velocity_is_extrapolated_exactly_by_every_rule_but_static():
    v = torch.tensor([0.2, -0.1, 0.05], dtype=torch.float64)
    errors = extrapolation_errors(accelerated([0.1, 0.0, 0.3], v.tolist(), [0.0, 0.0, 0.0]), (1, 5, 10), window=5)
    for h in (1, 5, 10):
        assert errors["static"][h] == pytest.approx(float(v.norm()) * h * DT, rel=1e-9)
        for rule in ("const_vel_1", "const_vel_w", "const_acc"):
            assert errors[rule][h] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("window", [1, 3, 5])
def test_uniform_acceleration_leaves_each_rule_its_closed_form_error(window):
    a = torch.tensor([0.0, 0.8, -0.6], dtype=torch.float64)  # |a| = 1 m/s^2, along v
    v = a / a.norm() * 0.1
    errors = extrapolation_errors(accelerated([0.0, 0.0, 0.0], v.tolist(), a.tolist()), (1, 5, 10), window=window)
    first, last = max(window, 2), FRAMES - 1 - 10
    mean_k = (first + last) / 2  # static's error is linear in k, with v and a along one line
    for h in (1, 5, 10):
        speed = float(v.norm()) + float(a.norm()) * mean_k * DT  # |v(t_k)| at the mean start frame
        assert errors["static"][h] == pytest.approx(speed * h * DT + 0.5 * h * h * DT * DT, rel=1e-9)
        # (c_k - c_{k-w}) / w = v_k dt - a w dt^2 / 2, so c_{k+h} - forecast = a dt^2 h (h + w) / 2
        assert errors["const_vel_w"][h] == pytest.approx(0.5 * DT * DT * h * (h + window), rel=1e-9)
        assert errors["const_vel_1"][h] == pytest.approx(0.5 * DT * DT * h * (h + 1), rel=1e-9)
        assert errors["const_acc"][h] == pytest.approx(0.0, abs=1e-12)


def test_too_short_a_stream_is_refused_with_its_length():
    with pytest.raises(ValueError, match="12 frames"):
        extrapolation_errors(torch.zeros(12, 3), (1, 5, 10), window=5)


@pytest.mark.parametrize("seed", range(4))
def test_the_spin_blind_pose_keeps_the_swing_and_drops_the_twist_about_the_body_axis(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    normal = np.cross(axis, rng.normal(size=3))  # an axis of swing, perpendicular to the body's
    normal /= np.linalg.norm(normal)
    start = Rotation.random(random_state=seed)
    swing = Rotation.from_rotvec(normal * rng.uniform(0.1, 1.5))
    twist = Rotation.from_rotvec(axis * rng.uniform(0.3, 2.5))
    now = start * swing * twist  # in the body's own frame: the twist about its axis, then the swing
    wxyz = lambda r: torch.tensor(np.roll(r.as_quat(), 1))  # scipy's xyzw -> wxyz
    blind = without_spin(wxyz(start), wxyz(now), torch.tensor(axis))
    expected = (start * swing).as_matrix()
    got = Rotation.from_quat(np.roll(blind.numpy(), -1)).as_matrix()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert np.linalg.norm((now.as_matrix() - expected)) > 0.1  # the twist was there to drop
