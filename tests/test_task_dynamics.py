"""Determinism, fixture motion against the closed-form law, speed variants, honest physics."""

import pytest
import torch

from conftest import NORMAL_IDS, grasp_in_place, hold_action, place
from physmani_ms.tasks import ALL_ENV_IDS, HIGH_SPEED_SCALE


def _rollout(env, seed: int, steps: int):
    """Initial env state, then the moving target's positions over ``steps`` held steps."""
    env.reset(seed=seed)
    state = env.unwrapped.get_state().clone()
    target = env.unwrapped.moving_target
    positions = [target.pose.p[0].clone()]
    for _ in range(steps):
        env.step(hold_action(env))
        positions.append(target.pose.p[0].clone())
    return state, torch.stack(positions)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_same_seed_same_episode(env_factory, env_id):
    env_a, env_b = env_factory(env_id), env_factory(env_id)
    state_a, path_a = _rollout(env_a, seed=7, steps=15)
    state_b, path_b = _rollout(env_b, seed=7, steps=15)
    assert torch.equal(state_a, state_b)
    assert torch.allclose(path_a, path_b, atol=1e-6)
    state_c, path_c = _rollout(env_a, seed=8, steps=15)
    assert not torch.allclose(state_a, state_c)


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_seeds_randomise_the_motion_law(env_factory, env_id):
    env = env_factory(env_id)
    laws = []
    for seed in range(12):
        env.reset(seed=seed)
        laws.append(env.unwrapped.motion.to_tensor()[0])
    laws = torch.stack(laws)
    speed_lo, speed_hi = env.unwrapped.speed_range
    assert ((laws[:, 2] >= speed_lo) & (laws[:, 2] <= speed_hi)).all()
    assert len(set(laws[:, 0].tolist())) == 2  # both patterns occur
    assert len(set(laws[:, 4].tolist())) == 2  # both directions occur
    assert laws[:, 5].unique().numel() == 12  # start phases differ


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_carrier_follows_the_closed_form_law(env_factory, env_id):
    env = env_factory(env_id)
    env.reset(seed=3)
    u = env.unwrapped
    for _ in range(30):
        env.step(hold_action(env))
        offset, velocity = u.fixture_offset_at(u.sim_time)
        assert torch.linalg.norm(u.fixture_carrier.pose.p - (u.fixture_center + offset)) < 3e-3
        assert torch.linalg.norm(u.fixture_carrier.linear_velocity - velocity) < 0.02 + 0.1 * torch.linalg.norm(velocity)


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_target_moves_and_high_travels_at_least_twice_as_far(env_factory, env_id):
    _, normal = _rollout(env_factory(env_id), seed=11, steps=40)
    _, high = _rollout(env_factory(env_id.replace("-v1", "High-v1")), seed=11, steps=40)
    path_normal = torch.linalg.norm(normal[1:] - normal[:-1], dim=1).sum()
    path_high = torch.linalg.norm(high[1:] - high[:-1], dim=1).sum()
    assert path_normal > 0.05
    assert path_high >= 2.0 * path_normal
    assert HIGH_SPEED_SCALE >= 2.0


def test_speed_scale_constructor_argument(env_factory):
    env_id = NORMAL_IDS[0]
    base, scaled = env_factory(env_id), env_factory(env_id, speed_scale=1.7)
    base.reset(seed=4)
    scaled.reset(seed=4)
    torch.testing.assert_close(scaled.unwrapped.motion.speed, 1.7 * base.unwrapped.motion.speed)


def test_state_dict_round_trip_restores_the_motion_law(env_factory):
    env_a, env_b = env_factory(NORMAL_IDS[0]), env_factory(NORMAL_IDS[0])
    env_a.reset(seed=5)
    for _ in range(5):
        env_a.step(hold_action(env_a))
    env_b.reset(seed=6)
    env_b.unwrapped.set_state_dict(env_a.unwrapped.get_state_dict())
    torch.testing.assert_close(env_b.unwrapped.motion.to_tensor(), env_a.unwrapped.motion.to_tensor())


# ------------------------------------------------------------------ carried by contact
def _carried(env, obj, steps=40):
    """Displacement of ``obj`` and of the fixture carrier over ``steps`` held steps."""
    u = env.unwrapped
    obj0, car0 = obj.pose.p[0].clone(), u.fixture_carrier.pose.p[0].clone()
    for _ in range(steps):
        env.step(hold_action(env))
    return obj.pose.p[0] - obj0, u.fixture_carrier.pose.p[0] - car0


@pytest.mark.parametrize("variant", ["", "High"])
def test_cube_rides_on_the_sled(env_factory, variant):
    env = env_factory(f"PhysManiPickCube{variant}-v1")
    env.reset(seed=2)
    moved, carrier = _carried(env, env.unwrapped.cube)
    assert torch.linalg.norm(carrier) > 0.05
    assert torch.linalg.norm(moved - carrier) < 0.005


@pytest.mark.parametrize("variant", ["", "High"])
def test_ball_in_the_basket_moves_with_the_hoop(env_factory, variant):
    env = env_factory(f"PhysManiDropHoop{variant}-v1")
    env.reset(seed=2)
    u = env.unwrapped
    place(u.ball, u.hoop.pose.p + torch.tensor([0.0, 0.0, u.hoop_height - u.basket_depth + 0.03]))
    moved, carrier = _carried(env, u.ball)
    assert torch.linalg.norm(carrier) > 0.05
    assert torch.linalg.norm(moved - carrier) < u.hoop_clear_radius
    assert u.evaluate()["success"].all()


@pytest.mark.parametrize("variant", ["", "High"])
def test_rubbish_in_the_bin_moves_with_the_bin(env_factory, variant):
    env = env_factory(f"PhysManiDepositRubbish{variant}-v1")
    env.reset(seed=2)
    u = env.unwrapped
    place(u.rubbish, u.bin.pose.p + torch.tensor([0.0, 0.0, u.bin_wall + 0.03]))
    moved, carrier = _carried(env, u.rubbish)
    assert torch.linalg.norm(carrier) > 0.05
    assert torch.linalg.norm(moved - carrier) < max(u.bin_inner_half)
    assert u.evaluate()["success"].all()


def test_grasped_cube_follows_the_gripper(env_factory):
    env = env_factory("PhysManiPickCube-v1", control_mode="pd_ee_delta_pos")
    env.reset(seed=0)
    u = env.unwrapped
    grasp_in_place(env, u.cube, u.cube_half_size)
    assert u.agent.is_grasping(u.cube).all()
    tcp0, cube0 = u.agent.tcp_pose.p[0].clone(), u.cube.pose.p[0].clone()
    action = torch.tensor([0.0, 0.0, 1.0, -1.0])  # up, gripper closed
    for _ in range(10):
        env.step(action)
    tcp_move, cube_move = u.agent.tcp_pose.p[0] - tcp0, u.cube.pose.p[0] - cube0
    assert tcp_move[2] > 0.05
    assert torch.linalg.norm(cube_move - tcp_move) < 0.01
