"""Remove Cup's expert: its approach direction against the simulated hanging cup, its rim grasp
against the cup's geometry, and slowed paths against their closed form."""

import numpy as np
import pytest

from physmani_ms.experts.planning import JointPath
from physmani_ms.experts.remove_cup import GRASP_OUTSIDE_WALL, RIM_RADIUS, RemoveCupExpert, rim_grasp
from physmani_ms.tasks.envs import make_task_env


@pytest.fixture(params=["PhysManiRemoveCup-v1", "PhysManiRemoveCupHigh-v1"])
def expert(request):
    env = make_task_env(request.param)
    env.reset(seed=3)
    yield RemoveCupExpert(env)
    env.close()


def test_back_off_follows_the_simulated_cup(expert):
    """A second after the reset, with the arm held still, the rim grasp predicted on the carrier
    is where the simulated cup's rim is, and backing off from it runs along the simulated cup's
    axis leant by ``approach_lean`` toward its centre line (the rack has turned by 0.3 to 1.5 rad
    meanwhile)."""
    task = expert.task
    grasp = expert.on_carrier(rim_grasp(task.cup.pose.sp, expert.axis))
    expert.target, expert.gripper, expert.steps = expert.qpos(), 1.0, 0
    expert.hold(20)
    cup = task.cup.pose.sp.to_transformation_matrix()
    predicted = grasp(expert.now)
    np.testing.assert_allclose(predicted.p, rim_grasp(task.cup.pose.sp, expert.axis).p, atol=3e-3)
    direction = (expert.back_off(predicted, 0.1).p - predicted.p) / 0.1
    outward = cup[:3, 1] * np.sign((predicted.p - cup[:3, 3]) @ cup[:3, 1])
    lean = expert.approach_lean
    expected = np.cos(lean) * cup[:3, 2] - np.sin(lean) * outward
    assert np.linalg.norm(direction) == pytest.approx(1.0, rel=1e-6)
    assert np.degrees(np.arccos(np.clip(direction @ expected, -1.0, 1.0))) < 2.0


def test_rim_grasp_straddles_the_wall_outside_its_mid_line(expert):
    """The grasp centre is on the cup's y axis (the branch), ``GRASP_OUTSIDE_WALL`` beyond the
    wall's mid-line on the side away from the rack's axis, and the fingers close along y."""
    task = expert.task
    cup = task.cup.pose.sp
    grasp = rim_grasp(cup, expert.axis)
    local = (cup.inv() * grasp).p
    assert abs(local[0]) < 0.01  # the grasp is lowered along world z, which tilts into the cup's x
    assert abs(local[1]) == pytest.approx(RIM_RADIUS + GRASP_OUTSIDE_WALL, abs=1e-6)
    outward = np.linalg.norm((grasp.p - expert.axis)[:2])
    assert outward > np.linalg.norm((cup.p - expert.axis)[:2])
    closing = grasp.to_transformation_matrix()[:3, 1]
    assert abs(closing @ cup.to_transformation_matrix()[:3, 1]) > 0.999


def test_slowed_path_keeps_its_ends_and_divides_its_speed():
    """A constant-velocity path taken 2.5x slower: same first and last rows, every row on the
    original line, and joint steps 2.5x smaller."""
    start, velocity = np.linspace(-1.0, 1.0, 7), np.linspace(0.02, 0.05, 7)
    path = JointPath(start + np.arange(21)[:, None] * velocity)
    slowed = path.slowed(2.5)
    assert slowed.num_steps == 51
    np.testing.assert_allclose(slowed.positions[[0, -1]], path.positions[[0, -1]])
    np.testing.assert_allclose(np.diff(slowed.positions, axis=0), np.tile(velocity / 2.5, (50, 1)), atol=1e-12)
