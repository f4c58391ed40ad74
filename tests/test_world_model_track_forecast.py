"""Forecasts from the model's own track (``forecast_velocity="track"``): each id's Gaussians are
moved on at the constant rigid velocity that carried them from the oldest committed state of the
history to the newest. Truth: a closed-form screw motion (a constant turn about a fixed axis
through the body's centroid plus a constant centroid velocity) written into the history, and
extrapolated by scipy's ``Rotation``, with no helper of the model's."""


import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.forecast import Forecast
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene

OMEGA = np.array([0.3, -0.5, 1.2])  # rad/s, world frame
VELOCITY = np.array([0.2, -0.1, 0.05])  # m/s of the centroid


@pytest.fixture(scope="module")
def model():
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "canonical.iters": 5, "canonical.densify_at": 4}))
    model.fit_canonical(RigidScene().frame(0.0))
    return model


def screw(points: np.ndarray, quats_xyzw: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Points [M, 3] and rotations of a rigid body after t s of the closed-form screw motion."""
    turn = Rotation.from_rotvec(OMEGA * t)
    centre = points.mean(0)
    moved = turn.apply(points - centre) + centre + VELOCITY * t
    return moved, (turn * Rotation.from_quat(quats_xyzw)).as_quat()


def test_track_forecast_extrapolates_the_historys_screw_motion(model):
    g = model.gaussians
    block = (g.labels == TARGET_ID).cpu().numpy()
    means0 = g.means.detach().double().cpu().numpy()
    quats0 = g.quats.detach().double().cpu().numpy()[:, [1, 2, 3, 0]]
    history = []
    for k in range(6):
        means, quats = means0.copy(), quats0.copy()
        means[block], quats[block] = screw(means0[block], quats0[block], k * DT)
        history.append(Forecast(k * DT, torch.tensor(means, dtype=torch.float32),
                                torch.tensor(quats[:, [3, 0, 1, 2]], dtype=torch.float32)))
    model.history, model.time = history, history[-1].time
    with torch.no_grad():
        g.means.copy_(history[-1].means)
        g.quats.copy_(history[-1].quats)

    forecasts = model.predict(10, DT, velocity="track")
    for h in (1, 5, 10):
        true_means, true_quats = screw(means0[block], quats0[block], (5 + h) * DT)
        got = forecasts[h - 1]
        assert got.time == pytest.approx((5 + h) * DT)
        np.testing.assert_allclose(got.means[torch.as_tensor(block)].double().numpy(), true_means, atol=2e-4)
        turned = Rotation.from_quat(got.quats[torch.as_tensor(block)].double().numpy()[:, [1, 2, 3, 0]])
        assert np.all((turned * Rotation.from_quat(true_quats).inv()).magnitude() < 2e-3)
        # The table never moved in the history, so it is not moved in the forecast.
        np.testing.assert_allclose(got.means[torch.as_tensor(~block)].numpy(), history[-1].means[torch.as_tensor(~block)].numpy(), atol=1e-6)


def test_track_forecast_holds_still_with_one_state_of_history(model):
    model.history = [model.current()]
    for state in model.predict(3, DT, velocity="track"):
        torch.testing.assert_close(state.means, model.gaussians.means.detach())


def test_unknown_forecast_velocity_is_one_clear_line(model):
    with pytest.raises(ValueError, match=r"unknown forecast velocity 'fast'; allowed: field, held, track"):
        model.predict(2, DT, velocity="fast")
