"""Determinism, fixture motion against the closed-form law, speed variants, honest physics."""

import pytest
import torch

from conftest import (
    NORMAL_IDS,
    grasp_in_place,
    hold_action,
    is_rotating,
    place,
    place_loop_on_wire,
    thread_along_wire,
)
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
        laws.append(env.unwrapped.motion)
    speed_lo, speed_hi = env.unwrapped.speed_range
    if is_rotating(env_id):
        speed = torch.cat([m.angular_speed for m in laws])
        start = torch.cat([m.start_angle for m in laws])
    else:
        speed = torch.cat([m.speed for m in laws])
        start = torch.cat([m.phase for m in laws])
        assert len(set(torch.cat([m.pattern for m in laws]).tolist())) == 2  # both patterns occur
    assert ((speed >= speed_lo) & (speed <= speed_hi)).all()
    assert len(set(torch.cat([m.direction for m in laws]).tolist())) == 2  # both directions occur
    assert start.unique().numel() == 12


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_fixture_joints_follow_the_closed_form_law(env_factory, env_id):
    """Driven-joint positions against the law (3 mm or 0.01 rad), their change over each step
    against the law's (5% of the speed), and for planar fixtures the carrier's world position.
    Velocities are compared as finite differences: PhysX's TGS solver reports joint velocities
    of driven fixtures several % low (see fixtures.py), while positions are exact."""
    env = env_factory(env_id)
    env.reset(seed=3)
    u = env.unwrapped
    rotating = is_rotating(env_id)
    speed = u.motion.angular_speed if rotating else u.motion.speed
    dt = u.control_timestep
    prev_q, prev_law = u.fixture_drive.qpos().clone(), u.motion.state(u.sim_time)[0]
    for _ in range(30):
        env.step(hold_action(env))
        q, law = u.fixture_drive.qpos().clone(), u.motion.state(u.sim_time)[0]
        assert (q - law).abs().max() < (0.01 if rotating else 3e-3)
        assert ((q - prev_q) / dt - (law - prev_law) / dt).abs().max() < 0.05 * speed
        prev_q, prev_law = q, law
        if not rotating:
            offset, _ = u.fixture_offset_at(u.sim_time)
            assert torch.linalg.norm(u.fixture_carrier.pose.p - (u.fixture_center + offset)) < 3e-3


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_target_moves_and_high_travels_at_least_twice_as_far(env_factory, env_id):
    _, normal = _rollout(env_factory(env_id), seed=11, steps=40)
    _, high = _rollout(env_factory(env_id.replace("-v1", "High-v1")), seed=11, steps=40)
    path_normal = torch.linalg.norm(normal[1:] - normal[:-1], dim=1).sum()
    path_high = torch.linalg.norm(high[1:] - high[:-1], dim=1).sum()
    assert path_normal > 0.03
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
    torch.testing.assert_close(env_b.unwrapped.fixture_center, env_a.unwrapped.fixture_center)
    for _ in range(5):  # and both continue alike (PhysX's solver caches are not in the state)
        env_a.step(hold_action(env_a))
        env_b.step(hold_action(env_b))
    torch.testing.assert_close(env_b.unwrapped.sim_time, env_a.unwrapped.sim_time)
    torch.testing.assert_close(env_b.unwrapped.fixture_drive.qpos(), env_a.unwrapped.fixture_drive.qpos(),
                               atol=1e-3, rtol=0)
    torch.testing.assert_close(env_b.unwrapped.get_state(), env_a.unwrapped.get_state(), atol=5e-3, rtol=0)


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


@pytest.mark.parametrize("variant", ["", "High"])
def test_ring_on_the_peg_stays_on_and_rotates_with_the_base(env_factory, variant):
    env = env_factory(f"PhysManiInsertPeg{variant}-v1")
    env.reset(seed=2)
    u = env.unwrapped
    place(u.ring, u.peg_tip() + torch.tensor([0.0, 0.0, 0.01]))  # dropped over the tip

    def ring_angle():
        d = (u.ring.pose.p - u.fixture_center)[0]
        return torch.atan2(d[1], d[0])

    yaw0, angle0 = u.fixture_drive.qpos()[0, 0].clone(), ring_angle()
    for _ in range(40):
        env.step(hold_action(env))
    turned = u.fixture_drive.qpos()[0, 0] - yaw0
    lag = torch.remainder(ring_angle() - angle0 - turned + torch.pi, 2 * torch.pi) - torch.pi
    assert turned.abs() > 0.3
    clearance = (u.ring_radius - u.ring_tube - u.peg_radius) / u.peg_offset  # rad the ring may trail
    assert lag.abs() < clearance + 0.02  # the ring went round with the base
    assert u.ring.pose.p[0, 2] < u.peg.pose.p[0, 2] + 0.02  # slid down to the base
    assert u.evaluate()["success"].all()


@pytest.mark.parametrize("env_id", ["PhysManiPlaceCup-v1", "PhysManiPlaceCupHigh-v1", "PhysManiRemoveCupHigh-v1"])
def test_hung_cup_stays_hung_for_two_seconds(env_factory, env_id):
    env = env_factory(env_id)
    env.reset(seed=4)
    u = env.unwrapped
    branch = u.branches[0]
    if "PlaceCup" in env_id:  # the Remove Cup tasks start hung
        yaw, _ = u.fixture_yaw_at(u.sim_time)
        pose = u.hanging_pose(yaw, u.fixture_center)
        place(u.cup, pose.p, pose.q)
    yaw0 = u.fixture_drive.qpos()[0, 0].clone()
    for _ in range(40):  # 2 s
        env.step(hold_action(env))
        assert u.cup_hangs_on(branch).all()
    assert (u.fixture_drive.qpos()[0, 0] - yaw0).abs() > 0.5


def test_loop_touching_the_wire_fails_the_episode(env_factory):
    env = env_factory("PhysManiBeatBuzz-v1")
    env.reset(seed=0)
    u = env.unwrapped
    place_loop_on_wire(env, 0.15)
    *_, info = env.step(hold_action(env))
    assert not info["fail"].any()  # around the wire, clear of it
    place_loop_on_wire(env, 0.15, radial_offset=(0.0, u.loop_radius - u.loop_tube - u.wire_radius + 0.002))
    assert u.evaluate()["fail"].all()  # the loop's tube overlaps the wire
    _, _, terminated, _, info = env.step(hold_action(env))
    assert info["fail"].all() and terminated.all()  # latched, and it ends the episode


def test_wand_knocking_the_wire_fails_the_episode(env_factory):
    """A real collision (the wand dropped onto the wire) is caught by its contact impulse."""
    env = env_factory("PhysManiBeatBuzz-v1")
    env.reset(seed=0)
    u = env.unwrapped
    place(u.wand, u.wire_point(0.15) + torch.tensor([0.04, 0.0, 0.03]))  # handle 3 cm above the wire
    assert not u.evaluate()["fail"].any()
    for _ in range(6):
        *_, info = env.step(hold_action(env))
    assert info["fail"].all()


def test_loop_steered_from_start_to_end_succeeds(env_factory):
    env = env_factory("PhysManiBeatBuzz-v1")
    u = env.unwrapped
    env.reset(seed=1)
    alongs = torch.linspace(u.wire_length - 0.01, u.end_zone - 0.02, 12).tolist()
    info = thread_along_wire(env, alongs)
    assert info["success"].all() and not info["fail"].any()
    env.reset(seed=1)  # starting mid-wire does not count
    info = thread_along_wire(env, alongs[4:])
    assert not info["success"].any()
