"""Beat the Buzz's expert: the loop's pose convention against the env's own measure, the
held wand's closed-form clearance against brute force, and time-aware path checks against
what the simulator's contacts say."""

import math

import numpy as np
import pytest
import sapien
import torch
from mani_skill.utils.structs.pose import Pose

from physmani_ms.experts.base import FIXTURE_POINT_RADIUS
from physmani_ms.experts.beat_buzz import BeatBuzzExpert, loop_on_wire
from physmani_ms.tasks.envs import make_task_env


@pytest.fixture
def expert():
    env = make_task_env("PhysManiBeatBuzz-v1")
    env.reset(seed=0)
    yield BeatBuzzExpert(env)
    env.close()


@pytest.mark.parametrize("along, sign, pitch, roll", [(0.2, 1.0, 0.0, 0.0), (0.1, -1.0, 0.4, 0.6), (0.25, 1.0, -0.3, -1.0)])
def test_loop_on_wire_is_where_the_env_measures_it(expert, along, sign, pitch, roll):
    """The wand placed at ``wire frame * loop_on_wire(...)`` has the env's own loop centre at
    ``along`` on the wire's axis, and its loop normal at ``cos(pitch)`` to the wire."""
    task = expert.task
    wand = expert.wire_frame(expert.now) * loop_on_wire(along, sign, pitch, roll)
    task.wand.set_pose(Pose.create_from_pq(torch.tensor(wand.p)[None], torch.tensor(wand.q)[None]))
    centre, normal = task.loop_in_wire_frame()
    np.testing.assert_allclose(centre[0].numpy(), [along, 0.0, 0.0], atol=1e-5)
    assert math.isclose(float(normal[0, 0]), sign * math.cos(pitch), abs_tol=1e-5)


def test_held_wand_clearance_matches_brute_force(expert):
    task = expert.task
    tcp = sapien.Pose(p=[0.0, 0.1, 0.3], q=[0.9, 0.1, -0.3, 0.2] / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    expert.held = sapien.Pose(p=[0.09, 0.0, 0.012], q=[0.3, 0.0, 0.95, 0.0] / np.linalg.norm([0.3, 0.95]))
    wand = (tcp * expert.held.inv()).to_transformation_matrix()
    # The wand's surfaces' centre lines, densely sampled: the loop's circle and the handle's axis.
    angles = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    ring = np.stack([task.loop_radius * np.cos(angles), task.loop_radius * np.sin(angles), 0 * angles], 1)
    handle = np.stack([np.linspace(task.loop_radius, task.loop_radius + 2 * task.handle_half[0], 800),
                       np.zeros(800), np.zeros(800)], 1)
    rng = np.random.default_rng(0)
    centre = wand[:3, 3]
    for _ in range(200):
        point = centre + rng.uniform(-0.15, 0.15, 3)
        local = wand[:3, :3].T @ (point - centre)
        clear = (np.linalg.norm(ring - local, axis=1).min() > task.loop_tube + FIXTURE_POINT_RADIUS
                 and np.linalg.norm(handle - local, axis=1).min() > task.handle_half[1] + FIXTURE_POINT_RADIUS)
        assert expert.held_clear_of(tcp, point[None]) == clear


def _fixture_contact(env) -> bool:
    u = env.unwrapped
    robot = {link.name for link in u.agent.robot.links}
    for contact in u.scene.sub_scenes[0].get_contacts():
        names = {body.entity.name for body in contact.bodies}
        if names & robot and names & {"wire", "fixture_carrier"} and any(np.linalg.norm(p.impulse) > 0 for p in contact.points):
            return True
    return False


def _wire_heading(seed: int, t: float) -> np.ndarray:
    env = make_task_env("PhysManiBeatBuzz-v1")
    env.reset(seed=seed)
    heading = BeatBuzzExpert(env).wire_frame(t).to_transformation_matrix()[:3, 0]
    env.close()
    return heading


def test_path_check_in_time_agrees_with_the_simulator():
    """The hand moved to a point on the wire's circle and held there: judged blocked when the
    wire will sweep through it (and the simulated arm is hit), clear when the wire is still
    far round (and the simulated arm touches nothing)."""
    seed = next(s for s in range(50) if _wire_heading(s, 4.0)[0] < -0.8)  # toward the robot in 4 s
    verdicts = {}
    for case, meet_in in (("wire there", 0.0), ("wire away", 2.0)):
        env = make_task_env("PhysManiBeatBuzz-v1")
        env.reset(seed=seed)
        expert = BeatBuzzExpert(env)
        task = expert.task
        # Where the wire points in 4 s, the closed fingers' tips 1 cm below it.
        heading = expert.wire_frame(4.0).to_transformation_matrix()[:3, 0]
        spot = task.fixture_center[0].numpy() + 0.15 * heading + [0.0, 0.0, task.wire_height - 0.01]
        path = expert.arm.plan_rrt(sapien.Pose(p=spot, q=[0.0, 1.0, 0.0, 0.0]), expert.qpos())
        rows = np.concatenate([path.positions, np.repeat(path.positions[-1:], 10, axis=0)])
        # Start so that the hold ends as the wire arrives ("there"), or 2 s before it does.
        start = round((4.0 - meet_in - len(rows) * expert.dt) / expert.dt)
        for _ in range(start):
            env.step(np.concatenate([rows[0], [-1.0]]).astype(np.float32))
        judged_clear = expert.clear_of_fixture(rows, expert.now)
        hit = False
        for row in np.concatenate([rows, np.repeat(rows[-1:], 6, axis=0)]):
            env.step(np.concatenate([row, [-1.0]]).astype(np.float32))
            hit |= _fixture_contact(env)
        env.close()
        verdicts[case] = (judged_clear, hit)
    assert verdicts == {"wire there": (False, True), "wire away": (True, False)}
