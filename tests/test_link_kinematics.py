"""ArmPlanner.link_poses (forward kinematics of every link) against the simulator's own link poses
at random joint vectors set in a fresh env, and ArmPlanner.planned_link_poses (the robot's plan
for a world-model forecast) against the link poses of a recorded expert episode."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physmani_ms.experts import expert_for
from physmani_ms.experts.planning import JOINT_DELAY, ArmPlanner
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


class _Stop(Exception):
    pass


class _Recorder(gym.Wrapper):
    """Keeps each step's arm target, and the joints and link poses after it; stops after ``limit`` steps."""

    def __init__(self, env, limit):
        super().__init__(env)
        self.limit, self.targets, self.joints, self.links = limit, [], [], []

    def step(self, action):
        out = self.env.step(action)
        robot = self.env.unwrapped.agent.robot
        self.targets.append(np.asarray(action, dtype=np.float64).reshape(-1)[:7])
        self.joints.append(robot.get_qpos()[0].cpu().numpy().astype(np.float64))
        self.links.append({int(link.per_scene_id[0]): link.pose.raw_pose[0].cpu().numpy() for link in robot.get_links()})
        if len(self.targets) >= self.limit:
            raise _Stop
        return out


def test_the_plan_of_the_experts_next_targets_is_where_the_links_go():
    """Links planned from the expert's next H targets, with the joint PD's lag, land where the
    simulator takes them; planned as if the joints reached each target at once, they are off."""
    H, steps = 6, 45
    env = _Recorder(make_task_env("PhysManiPickCube-v1"), steps)
    env.reset(seed=0)
    with pytest.raises(_Stop):
        expert_for("PhysManiPickCube-v1")(env).run()
    planner = ArmPlanner(env.unwrapped)
    errors = {JOINT_DELAY: [], 0.0: []}
    for t0 in range(2, steps - H, 4):
        for delay in errors:
            plan = planner.planned_link_poses(env.joints[t0], env.targets[t0 - 1:t0 + 1], env.targets[t0 + 1:t0 + 1 + H], delay)
            for link, poses in plan.items():
                assert poses.shape == (H + 1, 7)
                errors[delay] += [np.linalg.norm(poses[k, :3] - env.links[t0 + k][link][:3]) for k in range(1, H + 1)]
    env.close()
    lagged, told = np.mean(errors[JOINT_DELAY]), np.mean(errors[0.0])
    assert lagged < 0.004 and lagged < 0.5 * told, (lagged, told)
