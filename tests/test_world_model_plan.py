"""Forecasts given the robot's plan (``WorldModel.predict(h, robot=...)``): a link's Gaussians follow
its planned poses, a body that the track shows riding on the link follows it too, and the rest of
the scene is forecast as without a plan. Truth: the plan's rigid motion applied by scipy to each
Gaussian, and constant-velocity tracks written into the model's history by hand."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.forecast import Forecast, riders
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene

LINK, RIDER, OTHER, TABLE = TARGET_ID, 7, 8, 0
V_LINK = torch.tensor([0.3, 0.0, 0.0])  # m/s, the link and its rider over the history
V_OTHER = torch.tensor([0.0, 0.2, 0.0])  # m/s, a body far from the link
FRAMES, H = 5, 4


@pytest.fixture(scope="module")
def model():
    """A model fitted to the synthetic scene, its block split into a link (lower half) and a body
    on it (upper half), a far corner of the table made a third body, and a history of FRAMES
    committed states in which the link and its rider moved at V_LINK, the third body at V_OTHER."""
    model = WorldModel(world_model_config("small", SYNTHETIC))
    model.fit_canonical(RigidScene().frame(0.0))
    g = model.gaussians
    labels, means = g.labels.clone(), g.means.detach()
    block = labels == TARGET_ID
    labels[block & (means[:, 2] > means[block, 2].median())] = RIDER
    labels[(labels == TABLE) & (means[:, 0] > 0.3) & (means[:, 1] > 0.3)] = OTHER
    g.labels = labels
    velocity = torch.zeros_like(means)
    velocity[(labels == LINK) | (labels == RIDER)] = V_LINK
    velocity[labels == OTHER] = V_OTHER
    model.time = (FRAMES - 1) * DT
    model.history = [Forecast(k * DT, means - velocity * (model.time - k * DT), g.quats.detach().clone())
                     for k in range(FRAMES)]
    return model


def plan_poses(model):
    """The link's planned poses [H + 1, 7]: from its centre now, back along -x at 0.4 m/s while
    turning about z at 3 rad/s (the reverse of its track)."""
    centre = model.gaussians.means.detach()[model.gaussians.labels == LINK].mean(0).numpy()
    poses = []
    for k in range(H + 1):
        xyzw = Rotation.from_rotvec([0.0, 0.0, 3.0 * k * DT]).as_quat()
        poses.append(np.concatenate([centre + [-0.4 * k * DT, 0.0, 0.0], [xyzw[3], *xyzw[:3]]]))
    return torch.tensor(np.array(poses), dtype=torch.float32)


def test_only_the_body_on_the_link_rides_on_it(model):
    assert riders(model.history, model.gaussians.labels, [LINK]) == {RIDER: LINK}


def test_the_link_and_its_rider_follow_the_plan_and_the_rest_is_forecast_as_without(model):
    poses = plan_poses(model)
    planned = model.predict(H, robot={LINK: poses})
    unplanned = model.predict(H)
    labels, now = model.gaussians.labels, model.gaussians.means.detach().numpy()
    carried = ((labels == LINK) | (labels == RIDER)).numpy()
    p0, r0 = poses[0, :3].numpy(), Rotation.from_quat(poses[0, [4, 5, 6, 3]].numpy())
    for k, (with_plan, without) in enumerate(zip(planned, unplanned), start=1):
        rk = Rotation.from_quat(poses[k, [4, 5, 6, 3]].numpy())
        truth = (rk * r0.inv()).apply(now[carried] - p0) + poses[k, :3].numpy()
        np.testing.assert_allclose(with_plan.means[carried].numpy(), truth, atol=1e-5)
        np.testing.assert_allclose(without.means[carried].numpy(), now[carried] + V_LINK.numpy() * k * DT, atol=1e-4)
        torch.testing.assert_close(with_plan.means[~torch.tensor(carried)], without.means[~torch.tensor(carried)])
        other = (labels == OTHER).numpy()
        np.testing.assert_allclose(with_plan.means[other].numpy(), now[other] + V_OTHER.numpy() * k * DT, atol=1e-4)


def test_a_plan_of_the_wrong_length_is_refused(model):
    with pytest.raises(ValueError, match=r"robot\[1\] has shape \(3, 7\); allowed: \(5, 7\)"):
        model.predict(H, robot={LINK: torch.zeros(3, 7)})
