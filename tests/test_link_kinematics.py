"""ArmPlanner.link_poses (forward kinematics of every link, the robot's plan for a world-model
forecast) against the simulator's own link poses at random joint vectors set in a fresh env."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physmani_ms.experts.planning import ArmPlanner
from physmani_ms.tasks.envs import make_task_env


@pytest.fixture(scope="module")
def env():
    env = make_task_env("PhysManiPickCube-v1")
    env.reset(seed=3)
    yield env.unwrapped
    env.close()


def test_every_links_pose_is_the_simulators(env):
    robot, planner = env.agent.robot, ArmPlanner(env)
    limits = robot.get_qlimits()[0].cpu().numpy()
    rng = np.random.default_rng(0)
    for _ in range(3):
        qpos = rng.uniform(limits[:, 0], limits[:, 1])
        robot.set_qpos(qpos[None].astype(np.float32))
        poses = planner.link_poses(qpos)
        assert sorted(poses) == sorted(int(link.per_scene_id[0]) for link in robot.get_links())
        for link in robot.get_links():
            truth = link.pose.raw_pose[0].cpu().numpy().astype(np.float64)
            fk = poses[int(link.per_scene_id[0])]
            np.testing.assert_allclose(fk[:3], truth[:3], atol=1e-5)
            turn = Rotation.from_quat(fk[[4, 5, 6, 3]]) * Rotation.from_quat(truth[[4, 5, 6, 3]]).inv()
            assert turn.magnitude() < 1e-5, link.get_name()
