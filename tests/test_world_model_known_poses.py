"""Bodies of known motion (``known_poses=True``): the Gaussians of a body whose pose is given move
rigidly with it instead of through f_vel, forecasts hold them, and their velocity components are
zero. The reference is the synthetic scene's closed-form pose (translation plus a turn about z),
applied with scipy's ``Rotation``; bad input fails in one line."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import TARGET_ID, RigidScene

DT = 0.05
# refine_iters=0: no property refinement after the move, so the carried Gaussians are exact.
SYNTHETIC = {"image_size": None, "canonical.num_gaussians": 500, "canonical.densify_to": 550, "canonical.iters": 20, "canonical.densify_at": 10, "update.refine_iters": 0}


@pytest.fixture(scope="module")
def scene():
    return RigidScene(velocity=(0.3, 0.1, 0.0), yaw_rate=2.0)


def known(scene, t: float) -> dict:
    return {TARGET_ID: scene.pose(t)}


def expected(points: np.ndarray, pose0: torch.Tensor, pose1: torch.Tensor) -> np.ndarray:
    """Closed form: points on the body at pose0, with the body moved to pose1 (scipy, xyzw)."""
    r0 = Rotation.from_quat(pose0[[4, 5, 6, 3]].numpy())
    r1 = Rotation.from_quat(pose1[[4, 5, 6, 3]].numpy())
    return r1.apply(r0.inv().apply(points - pose0[:3].numpy())) + pose1[:3].numpy()


def test_known_bodies_move_with_their_poses_and_are_held_in_forecasts(scene):
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "known_poses": True}))
    model.fit_canonical(scene.frame(0.0), known_poses=known(scene, 0.0))
    block = model.gaussians.labels == TARGET_ID
    start = model.gaussians.means[block].detach().numpy().astype(np.float64)
    start_quats = model.gaussians.quats[block].detach()
    for k in range(1, 5):
        report = model.update(scene.frame(k * DT), k * DT, known_poses=known(scene, k * DT))
        assert not report.rolled_back
        now = model.gaussians.means[block].detach().numpy()
        np.testing.assert_allclose(now, expected(start, scene.pose(0.0), scene.pose(k * DT)), atol=2e-5)
    # Orientations turned by the body's rotation: the Gaussians' rotations relative to the start
    # equal the body's 4 * DT * yaw_rate about z.
    q = model.gaussians.quats[block].detach()
    turned = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()) * Rotation.from_quat(start_quats[:, [1, 2, 3, 0]].numpy()).inv()
    np.testing.assert_allclose(turned.as_rotvec(), np.tile([0.0, 0.0, 4 * DT * scene.yaw_rate], (len(q), 1)), atol=1e-4)
    # Forecasts hold them; the model reports no velocity for them.
    present = model.gaussians.means[block].detach()
    for forecast in model.predict(5):
        torch.testing.assert_close(forecast.means[block], present)
    _, V = model.velocity_components()
    assert bool((V[block] == 0).all()) and bool((V[~block] != 0).any())


def test_known_poses_bad_input_is_one_clear_line(scene):
    frame = scene.frame(0.0)
    with pytest.raises(ValueError, match="known_poses=True in the config"):
        WorldModel(world_model_config("small", {**SYNTHETIC, "known_poses": True})).fit_canonical(frame)
    with pytest.raises(ValueError, match="config has known_poses=False"):
        WorldModel(world_model_config("small", SYNTHETIC)).fit_canonical(frame, known_poses=known(scene, 0.0))
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "known_poses": True}))
    model.fit_canonical(frame, known_poses=known(scene, 0.0))
    with pytest.raises(ValueError, match=r"lack segmentation ids \[1\]"):
        model.update(scene.frame(DT), DT, known_poses={7: scene.pose(DT)})
