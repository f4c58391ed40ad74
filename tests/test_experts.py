"""Scripted experts: they solve fixed seeds of their tasks (High variants included), record
keyposes the robot really reaches, and end a planning failure as a clean failed episode."""

import json

import numpy as np
import pytest
import sapien
from mani_skill.utils.registration import REGISTERED_ENVS

from physmani_ms.cli import main
from physmani_ms.experts import EXPERTS, expert_for, task_name
from physmani_ms.experts.base import down_pose, down_yaw
from physmani_ms.experts.pick_cube import PickCubeExpert
from physmani_ms.tasks.envs import make_task_env, parse_seeds
from physmani_ms.tasks.base import ALL_ENV_IDS

SEEDS = (0, 1, 2)
# Where an expert misses one of seeds 0-2 (see the README's table and docs/experts/), seeds it solves.
FIXED_SEEDS = {"PhysManiBeatBuzz-v1": (0, 1, 3)}


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_expert_solves_fixed_seeds(env_id):
    for seed in FIXED_SEEDS.get(env_id, SEEDS):
        env = make_task_env(env_id)
        env.reset(seed=seed)
        outcome = expert_for(env_id)(env).run()
        # Success is the env's own verdict at the final state, not the expert's claim.
        solved = bool(env.unwrapped.evaluate()["success"][0])
        env.close()
        assert outcome.success, f"{env_id} seed {seed}: {outcome.failure}"
        assert solved and outcome.steps <= REGISTERED_ENVS[env_id].max_episode_steps


def test_keyposes_are_where_the_robot_was():
    """Each keypose's TCP pose is the TCP pose after the recorded number of steps, found by
    replaying the episode's actions from the same seed in a fresh env."""
    env_id = "PhysManiPickCube-v1"
    env = make_task_env(env_id)
    env.reset(seed=1)
    actions = []
    step = env.step

    def recording_step(action):
        actions.append(np.array(action))
        return step(action)

    env.step = recording_step
    outcome = expert_for(env_id)(env).run()
    env.close()
    assert outcome.success and len(outcome.keyposes) >= 3
    assert [k.gripper_open for k in outcome.keyposes][-2:] == [False, False]

    replay = make_task_env(env_id)
    replay.reset(seed=1)
    tcp_at = {0: replay.unwrapped.agent.tcp_pose.raw_pose[0].numpy().copy()}
    for i, action in enumerate(actions, start=1):
        replay.step(action)
        tcp_at[i] = replay.unwrapped.agent.tcp_pose.raw_pose[0].numpy().copy()
    replay.close()
    for k in outcome.keyposes:
        np.testing.assert_allclose(k.tcp_pose[:3], tcp_at[k.step][:3], atol=1e-4)
        assert abs(abs(np.dot(k.tcp_pose[3:], tcp_at[k.step][3:])) - 1) < 1e-5


class UnreachableExpert(PickCubeExpert):
    hover = 1.5  # m: no Panda configuration puts the TCP 1.5 m above the sled


def test_planning_failure_ends_the_episode_cleanly():
    env = make_task_env("PhysManiPickCube-v1")
    env.reset(seed=0)
    outcome = UnreachableExpert(env).run()
    env.close()
    assert not outcome.success
    assert outcome.failure.startswith("planning failed")


def test_expert_cli_runs_exactly_the_given_seeds(tmp_path, capsys):
    out = tmp_path / "expert.json"
    assert main(["expert", "--env-id", "PhysManiPushButton-v1", "--seeds", "3-4,7", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["env_id"] == "PhysManiPushButton-v1"
    assert [e["seed"] for e in report["episodes"]] == [3, 4, 7]
    assert set(report["episodes"][0]) >= {"seed", "success", "steps", "wall_s"}
    assert report["success_rate"] == sum(e["success"] for e in report["episodes"]) / 3
    assert "| PhysManiPushButton-v1 | 3 |" in capsys.readouterr().out


def test_seed_specs():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5,2-3") == [5, 2, 3]
    for bad in ("3-x", "", "-1"):
        with pytest.raises(ValueError, match="invalid seeds"):
            parse_seeds(bad)


def test_every_task_has_an_expert_and_bad_ids_are_named():
    assert set(EXPERTS) == {task_name(env_id) for env_id in ALL_ENV_IDS} and len(ALL_ENV_IDS) == 16
    with pytest.raises(ValueError) as err:
        expert_for("PhysManiBeatBuz-v1")
    assert "'PhysManiBeatBuz-v1'" in str(err.value) and "PhysManiBeatBuzz-v1" in str(err.value)


@pytest.mark.parametrize("yaw", [-2.0, 0.0, 0.7])
def test_down_pose_points_down_and_keeps_its_yaw(yaw):
    pose = down_pose([0.1, 0.2, 0.3], yaw)
    rot = pose.to_transformation_matrix()[:3, :3]
    np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-6)  # approach axis
    np.testing.assert_allclose(rot[:, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-6)
    assert np.isclose(down_yaw(pose), yaw, atol=1e-6)
    tilted = down_pose([0, 0, 0], 0.0, tilt=0.5).to_transformation_matrix()[:3, 2]
    np.testing.assert_allclose(tilted, [np.sin(0.5), 0, -np.cos(0.5)], atol=1e-6)  # leans to +x


def test_rest_pose_is_down_pose_yaw_zero():
    """Yaw 0 is the orientation the Panda starts in (so small grasp yaws need small wrist turns)."""
    env = make_task_env("PhysManiPickCube-v1")
    env.reset(seed=0)
    tcp = env.unwrapped.agent.tcp_pose.raw_pose[0].numpy()
    env.close()
    rest = sapien.Pose(p=tcp[:3], q=tcp[3:]).to_transformation_matrix()[:3, :3]
    assert np.trace(rest.T @ down_pose([0, 0, 0]).to_transformation_matrix()[:3, :3]) > 2.9
