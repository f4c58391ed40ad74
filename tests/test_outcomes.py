"""Success is reachable by placing objects where it requires them, and is not free; rewards."""

import pytest
import torch

from conftest import NORMAL_IDS, grasp_in_place, hold_action, place, thread_along_wire
from physmani_ms.tasks import ALL_ENV_IDS


def _put_into_success(env) -> None:
    """Set poses (and, for a grasp, close the gripper) so that the task's success holds."""
    u = env.unwrapped
    name = type(u).__name__.replace("HighEnv", "Env")
    if name == "PickCubeEnv":
        grasp_in_place(env, u.cube, u.cube_half_size)
        assert u.agent.tcp_pose.p[0, 2] > u.lift_height  # the retracted start pose holds it high
    elif name == "PushButtonEnv":
        qpos = u.fixture.get_qpos().clone()
        qpos[:, u._button_qpos_index] = -1.2 * u.press_depth
        u.fixture.set_qpos(qpos)
    elif name == "DropHoopEnv":
        place(u.ball, u.hoop.pose.p + torch.tensor([0.0, 0.0, u.hoop_height - u.basket_depth + 0.03]))
    elif name == "DepositRubbishEnv":
        place(u.rubbish, u.bin.pose.p + torch.tensor([0.0, 0.0, u.bin_wall + 0.03]))
    elif name == "BeatBuzzEnv":  # success is a journey: carry the loop from the tip to the post
        thread_along_wire(env, torch.linspace(u.wire_length - 0.01, u.end_zone - 0.02, 12).tolist())
    elif name == "InsertPegEnv":
        place(u.ring, u.peg.pose.p + torch.tensor([0.0, 0.0, 0.03]))
    elif name == "PlaceCupEnv":
        yaw, _ = u.fixture_yaw_at(u.sim_time)
        pose = u.hanging_pose(yaw, u.fixture_center)
        place(u.cup, pose.p, pose.q)
    elif name == "RemoveCupEnv":
        spot = u.fixture_center - torch.tensor([u.turntable_radius + 0.15, 0.0, u.fixture_base_z - 0.001])
        place(u.cup, spot)
    else:
        raise AssertionError(f"no success placement for {name}")


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_reset_is_not_success_and_placement_is(env_factory, env_id):
    env = env_factory(env_id)
    for seed in range(3):
        env.reset(seed=seed)
        assert not env.unwrapped.evaluate()["success"].any()
    env.reset(seed=0)
    _put_into_success(env)
    assert env.unwrapped.evaluate()["success"].all()


def test_near_misses_are_not_success(env_factory):
    """Just outside the success regions: beside the basket, above the bin, a half press, a ring
    resting on the peg's tip, a cup upright but on the turntable, a cup lying on its side."""
    env = env_factory("PhysManiDropHoop-v1")
    env.reset(seed=0)
    u = env.unwrapped
    place(u.ball, u.hoop.pose.p + torch.tensor([0.0, u.hoop_radius + 0.05, u.hoop_height - 0.05]))
    assert not u.evaluate()["success"].any()

    env = env_factory("PhysManiDepositRubbish-v1")
    env.reset(seed=0)
    u = env.unwrapped
    place(u.rubbish, u.bin.pose.p + torch.tensor([0.0, 0.0, u.bin_height + 0.03]))
    assert not u.evaluate()["success"].any()

    env = env_factory("PhysManiPushButton-v1")
    env.reset(seed=0)
    u = env.unwrapped
    qpos = u.fixture.get_qpos().clone()
    qpos[:, u._button_qpos_index] = -0.5 * u.press_depth
    u.fixture.set_qpos(qpos)
    assert not u.evaluate()["success"].any()

    env = env_factory("PhysManiInsertPeg-v1")
    env.reset(seed=0)
    u = env.unwrapped
    place(u.ring, u.peg_tip() + torch.tensor([0.0, 0.0, 0.005]))
    assert not u.evaluate()["success"].any()

    env = env_factory("PhysManiRemoveCup-v1")
    env.reset(seed=0)
    u = env.unwrapped
    on_turntable = u.fixture_center + torch.tensor([0.07, 0.0, 2 * u.turntable_half_height])
    place(u.cup, on_turntable)
    assert not u.evaluate()["success"].any()
    on_its_side = u.fixture_center - torch.tensor([u.turntable_radius + 0.15, 0.0, -0.036])
    place(u.cup, on_its_side, torch.tensor([[0.7071068, 0.7071068, 0.0, 0.0]]))
    assert not u.evaluate()["success"].any()


def test_released_button_springs_back(env_factory):
    env = env_factory("PhysManiPushButton-v1")
    env.reset(seed=0)
    u = env.unwrapped
    _put_into_success(env)
    for _ in range(10):
        env.step(hold_action(env))
    assert u.button_depression.abs().max() < 0.002
    assert not u.evaluate()["success"].any()


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_sparse_reward_is_success(env_factory, env_id):
    env = env_factory(env_id, reward_mode="sparse")
    env.reset(seed=0)
    _, reward, *_ = env.step(hold_action(env))
    assert float(reward[0]) == 0.0
    env.reset(seed=0)
    _put_into_success(env)
    u = env.unwrapped
    info = u.get_info()
    assert float(u.get_reward(obs=None, action=hold_action(env), info=info)[0]) == 1.0


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_normalized_dense_reward_is_staged(env_factory, env_id):
    env = env_factory(env_id, reward_mode="normalized_dense")
    env.reset(seed=0)
    rewards = []
    for _ in range(5):
        _, reward, *_ = env.step(env.action_space.sample())
        rewards.append(float(reward[0]))
    assert all(0.0 <= r < 0.5 for r in rewards)  # far from the goal, nothing grasped
    _put_into_success(env)
    u = env.unwrapped
    success_reward = u.compute_normalized_dense_reward(obs=None, action=hold_action(env), info=u.get_info())
    assert float(success_reward[0]) == pytest.approx(1.0)


def test_dense_reward_rewards_approaching_the_object(env_factory):
    env = env_factory("PhysManiPickCube-v1", reward_mode="dense")
    env.reset(seed=0)
    u = env.unwrapped
    far = float(u.compute_dense_reward(obs=None, action=None, info=u.get_info())[0])
    tcp = u.agent.tcp_pose.p.clone()
    place(u.cube, tcp + torch.tensor([0.0, 0.0, -0.1]))
    near = float(u.compute_dense_reward(obs=None, action=None, info=u.get_info())[0])
    assert near > far


def test_cup_stands_upright_on_the_table(env_factory):
    env = env_factory("PhysManiRemoveCup-v1")
    env.reset(seed=0)
    _put_into_success(env)
    for _ in range(20):
        *_, info = env.step(hold_action(env))
    assert info["cup_upright"].all() and info["success"].all()
