"""Timed actions in the closed loop, against the simulator's own kinematics: a chunk along a
closed-form line is commanded on it, the expert's trajectory is replayed step by step, latency
delays a command by exactly its steps, and a timed keypose is not reached before its step.

The reference forward kinematics is SAPIEN's: a second env's Panda set to a joint vector
(``set_qpos``) and its TCP link's pose read back, not the project's pinocchio helper."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physmani_ms.actions import TimedAction
from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import ExpertTrajectoryPolicy, TimedPolicy
from physmani_ms.experts import expert_for

ENV_ID = "PhysManiPickCube-v1"
DT = 0.05  # s per control step


class ActionLog(gym.Wrapper):
    """Keeps every action stepped (the reference for what the loop commanded) and whether the
    task was solved after it."""

    def __init__(self, env):
        super().__init__(env)
        self.actions, self.solved, self.proprio = [], [], []

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self.proprio = [self._proprio()]
        return out

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
        out = super().step(action)
        self.solved.append(bool(out[4]["success"][0]))
        self.proprio.append(self._proprio())
        return out

    def _proprio(self):
        """The sim's TCP pose and finger opening after the steps taken so far."""
        agent = self.env.unwrapped.agent
        qpos = agent.robot.get_qpos()[0].numpy()
        return np.concatenate([agent.tcp.pose.raw_pose[0].numpy(), [qpos[7] + qpos[8]]])


def _env(env_id=ENV_ID, **kwargs):
    return ActionLog(gym.make(env_id, obs_mode="state", control_mode="pd_joint_pos", render_backend="none", **kwargs))


class SimKinematics:
    """The TCP pose [7] (p, wxyz) the simulator gives a joint vector: a Panda in its own env."""

    def __init__(self, env_id=ENV_ID):
        self.env = gym.make(env_id, obs_mode="state", control_mode="pd_joint_pos", render_backend="none")
        self.env.reset(seed=0)
        self.robot = self.env.unwrapped.agent.robot

    def tcp(self, arm_qpos) -> np.ndarray:
        qpos = self.robot.get_qpos().clone()
        qpos[0, :7] = qpos.new_tensor(np.asarray(arm_qpos, dtype=np.float32))
        self.robot.set_qpos(qpos)
        return self.env.unwrapped.agent.tcp_pose.raw_pose[0].numpy().astype(np.float64)

    def close(self):
        self.env.close()


def _errors(pose, reference):
    """(mm, deg) between two [7] poses, by scipy (scalar-last quaternions)."""
    angle = (Rotation.from_quat(np.roll(pose[3:], -1)).inv() * Rotation.from_quat(np.roll(reference[3:], -1))).magnitude()
    return 1000 * float(np.linalg.norm(pose[:3] - reference[:3])), float(np.degrees(angle))


@pytest.fixture(scope="module")
def kinematics():
    sim = SimKinematics()
    yield sim
    sim.close()


class LineChunks(TimedPolicy):
    """Chunks on the line p(s) = start + s * dt * velocity, orientation fixed, for steps
    t + 1 ... t + J; command k is raised by ``k * rise`` m, so that a step's command tells
    which chunk it came from."""

    def __init__(self, start, velocity, horizon=16, rise=0.0, gripper_open=True):
        super().__init__("chunk", horizon)
        self.start, self.velocity, self.rise, self.open = np.asarray(start), np.asarray(velocity), rise, gripper_open

    def reset(self, seeds, env_id):
        self.queries, self.proprio = [], []

    def pose(self, s, k=0):
        p = self.start[:3] + s * DT * self.velocity + [0.0, 0.0, k * self.rise]
        return np.concatenate([p, self.start[3:]])

    def query(self, task, obs, env_ids, step, proprio):
        k = len(self.queries)
        self.queries.append(step)
        self.proprio.append(proprio[0])
        poses = np.stack([self.pose(s, k) for s in range(step + 1, step + self.horizon + 1)])
        return [TimedAction.chunk(poses, [self.open] * self.horizon)]


def _start_pose(kinematics, env):
    env.reset(seed=0)
    return kinematics.tcp(env.unwrapped.agent.robot.get_qpos()[0, :7].numpy())


def test_a_chunk_on_a_line_is_commanded_on_the_line(kinematics):
    """0.1 m/s along y then down: every step's joint target puts the simulator's TCP within
    2 mm and 0.5 deg of that step's waypoint, with no planned segment."""
    env = _env(max_episode_steps=40)
    try:
        policy = LineChunks(_start_pose(kinematics, env), [0.0, 0.1, -0.05])
        record = run_closed_loop(env, policy, ENV_ID, [0], 10, Latency.parse("0"))[0]
        assert record["planned_segments"] == 0 and record["steps"] == len(env.actions) == 40
        for s, action in enumerate(env.actions, start=1):
            mm, deg = _errors(kinematics.tcp(action[:7]), policy.pose(s))
            assert mm < 2.0 and deg < 0.5, (s, mm, deg)
    finally:
        env.close()


@pytest.mark.parametrize("latency_ms", [100, 250])
def test_latency_delays_each_chunk_by_exactly_its_steps(kinematics, latency_ms):
    """Each chunk is raised 1 cm over the one before: with L steps of latency, a chunk queried
    at t commands from step t + L + 1, and the previous chunk's waypoints of steps t + 1 ...
    t + L are executed until then (the arm holds before the first chunk arrives). Each query
    gets the sim's TCP pose and finger opening at steps t - 20, t - 10 and t (clamped at 0)."""
    lag = Latency.parse(str(latency_ms)).steps(0.0, DT)
    env = _env(max_episode_steps=45)
    try:
        env.reset(seed=0)
        reset_target = env.unwrapped.agent.robot.get_qpos()[0, :7].numpy().astype(np.float64)
        policy = LineChunks(_start_pose(kinematics, env), [0.0, 0.1, 0.0], rise=0.01)
        run_closed_loop(env, policy, ENV_ID, [0], 10, Latency.parse(str(latency_ms)))
        assert policy.queries == [0, 10, 20, 30, 40]
        for t, given in zip(policy.queries, policy.proprio):  # the history the dataset's samples have
            np.testing.assert_allclose(given, np.stack([env.proprio[max(0, t - 20)], env.proprio[max(0, t - 10)],
                                                        env.proprio[t]]), atol=1e-6)
        actions = np.stack(env.actions)
        np.testing.assert_allclose(actions[:lag, :7], np.tile(reset_target, (lag, 1)), atol=1e-6)
        for k, t in enumerate(policy.queries):
            executed = {s: k - 1 for s in range(t + 1, t + lag + 1)} if k else {}
            executed[t + lag + 1] = k
            for s, chunk in executed.items():
                if s > len(actions):
                    continue
                mm, _ = _errors(kinematics.tcp(actions[s - 1, :7]), policy.pose(s, chunk))
                assert mm < 2.0, (k, s, chunk, mm)
    finally:
        env.close()


class OneKeypose(TimedPolicy):
    def __init__(self, pose, offset):
        super().__init__("keypose", 16)
        self.pose, self.offset = pose, offset

    def reset(self, seeds, env_id):
        self.queries = []

    def query(self, task, obs, env_ids, step, proprio):
        self.queries.append(step)
        return [TimedAction.keypose(self.pose, False, self.offset - step) if step < self.offset else TimedAction()]


def test_a_timed_keypose_is_not_reached_before_its_step(kinematics):
    """A keypose 21 cm away, due at step 30: the commanded TCP closes in on it, gets within
    1 mm at step 30 and not before (5 steps earlier it is still over 1 cm away), then holds;
    the gripper closes from step 31 on."""
    env = _env(max_episode_steps=40)
    try:
        start = _start_pose(kinematics, env)
        goal = np.concatenate([start[:3] + [0.1, 0.15, -0.1], start[3:]])
        due = 30
        record = run_closed_loop(env, OneKeypose(goal, due), ENV_ID, [0], 10, Latency.parse("0"))[0]
        assert record["late_arrivals"] == 0 and record["planning_failures"] == 0
        distance = np.array([_errors(kinematics.tcp(a[:7]), goal)[0] for a in env.actions])
        first = int(np.argmax(distance < 1.0)) + 1  # the first step whose command is within 1 mm
        assert first == due and distance[due - 6] > 10.0, distance[:due].round(1)
        assert np.all(np.diff(distance[:due]) <= 1e-6) and np.all(distance[due - 1:] < 1.0)  # closing in, then held
        grip = np.array([a[7] for a in env.actions])
        assert np.all(grip[:due] == 1.0) and np.all(grip[due:] == -1.0)
    finally:
        env.close()


@pytest.mark.parametrize("env_id, seed", [(ENV_ID, 0), ("PhysManiBeatBuzzHigh-v1", 1)])
def test_expert_trajectory_replays_the_expert(env_id, seed):
    """The expert's chunks through the loop: at every step the gripper command is the expert's
    and the simulator's TCP of the joint target is within 2 mm and 0.5 deg of the expert's, and
    the task is solved at the step the expert
    first solved it (the expert's script goes on after that; the loop stops there). The joints
    themselves are not bounded: a waypoint is a pose, and the 7-joint arm's redundancy leaves
    IK a null-space drift from the expert's own RRT paths (15 mrad on Pick Cube seed 0, 0.25 rad
    on Beat the Buzz High seed 1, measured), so the issue's 1e-3 rad cannot hold.
    Beat the Buzz High seed 1 is the one whose expert moves a joint at 2.1x the Panda's limit."""
    reference = _env(env_id)
    sim = SimKinematics(env_id)
    env = _env(env_id)
    try:
        reference.reset(seed=seed)
        outcome = expert_for(env_id)(reference).run()
        expected = np.stack(reference.actions)
        record = run_closed_loop(env, ExpertTrajectoryPolicy("chunk", 16), env_id, [seed], 10, Latency.parse("0"))[0]
        actions = np.stack(env.actions)
        first_success = reference.solved.index(True) + 1
        assert outcome.success and record["success"] and record["steps"] == first_success == len(actions)
        assert record["expert_success"] and record["planned_segments"] == 0
        expected = expected[:len(actions)]
        np.testing.assert_array_equal(actions[:, 7], expected[:, 7])
        for got, want in zip(actions, expected):
            mm, deg = _errors(sim.tcp(got[:7]), sim.tcp(want[:7]))
            assert mm < 2.0 and deg < 0.5
    finally:
        for e in (reference, env, sim):
            e.close()


def test_a_timed_action_refuses_bad_offsets():
    with pytest.raises(ValueError, match=r"invalid waypoint offsets \[2, 2\]"):
        TimedAction([2, 2], np.zeros((2, 7)), [True, True])
