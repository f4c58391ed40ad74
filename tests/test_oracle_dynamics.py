"""The oracle dynamics source against bodies moving with known velocities: a free cube given a
velocity and spin (closed form), and the driven fixtures' carriers against the finite-difference
motion of their poses over one control step."""

import numpy as np
import pytest
import sapien
import torch

from conftest import make_env
from physmani_ms.policy.dynamics import oracle_components


def _point_velocity(components: np.ndarray, p: np.ndarray) -> np.ndarray:
    """v(p) = t + w x p, with w = (w_x, w_y, w_z) read from [v_x, v_y, v_z, w_z, w_y, w_x]."""
    w = components[[5, 4, 3]]
    return components[:3] + np.cross(w, p)


def test_a_spinning_cube_gives_its_rigid_motion():
    env = make_env("PhysManiPickCube-v1")
    try:
        env.reset(seed=0)
        task = env.unwrapped
        v, w = np.array([0.1, -0.2, 0.05]), np.array([0.3, -1.0, 2.0])
        task.cube.set_linear_velocity(torch.tensor(v[None], dtype=torch.float32))
        task.cube.set_angular_velocity(torch.tensor(w[None], dtype=torch.float32))
        centre = task.cube.pose.p[0].numpy().astype(np.float64)
        seg = torch.tensor([[int(task.cube.per_scene_id[0]), 0]])  # the cube and the background
        comps = oracle_components(task, seg)[0].numpy().astype(np.float64)
        np.testing.assert_allclose(comps[0, 3:], w[::-1], atol=1e-5)
        np.testing.assert_allclose(comps[0, :3], v - np.cross(w, centre), atol=1e-5)
        corner = centre + np.array([0.02, 0.02, 0.02])
        np.testing.assert_allclose(_point_velocity(comps[0], corner), v + np.cross(w, corner - centre), atol=1e-5)
        assert not comps[1].any()
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["PhysManiPickCube-v1", "PhysManiInsertPeg-v1"])
def test_the_fixture_moves_as_its_components_say(env_id):
    """A point fixed on the carrier, 8 cm off its origin (which a turntable's axis goes through),
    over one 50 ms step against the components' velocity there, averaged over the step's ends
    (within 3%: the drive tracks the law closely, and the law is smooth)."""
    env = make_env(env_id, control_mode="pd_joint_pos")
    try:
        env.reset(seed=1)
        task = env.unwrapped
        hold = np.concatenate([task.agent.robot.get_qpos()[0, :7].numpy(), [1.0]])
        for _ in range(3):
            env.step(hold)
        carrier = task.fixture_carrier
        seg = torch.tensor([[int(carrier.per_scene_id[0])]])
        point = lambda: np.asarray((carrier.pose.sp * sapien.Pose(p=[0.08, 0.0, 0.02])).p, dtype=np.float64)  # noqa: E731
        before, comps_before = point(), oracle_components(task, seg)[0, 0].numpy()
        env.step(hold)
        after, comps_after = point(), oracle_components(task, seg)[0, 0].numpy()
        measured = (after - before) / task.control_timestep
        predicted = (_point_velocity(comps_before.astype(np.float64), before)
                     + _point_velocity(comps_after.astype(np.float64), after)) / 2
        assert np.linalg.norm(measured) > 0.01
        assert np.linalg.norm(predicted - measured) < 0.03 * np.linalg.norm(measured) + 1e-4
    finally:
        env.close()
