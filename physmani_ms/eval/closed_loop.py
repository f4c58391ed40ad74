"""The closed loop of a keypose policy: query, wait out the latency, plan, execute, repeat.

Per env, at every control step (50 ms of sim time):
- **Query** the policy when the last keypose has been reached (its path executed, and a gripper
  change held for :data:`GRIP_STEPS`), or ``query_every`` steps after the last query, whichever
  comes first; never while a keypose is still on its way (latency).
- **Latency**: the new keypose arrives ``latency.steps(...)`` steps after the query
  (``latency.py``); until then the arm keeps executing its previous target.
- **Plan** from the arm's current joint target to the keypose with the experts' ``ArmPlanner``:
  a screw motion where the straight line is feasible, else RRT-Connect, both retimed by TOPP-RA.
  A planning failure holds the arm and is counted, never raised.
- **Execute** the path row by row in ``pd_joint_pos``, while the scene keeps moving; the
  keypose's gripper command is applied on arrival.

Batched: ``env`` may hold N envs (the GPU sim); each env keeps its own target and phase, and
all step together (idle envs send their hold row). Planning runs per env on CPU. An env's
episode ends at its first success (ManiSkill's ``success_once``) or when the env truncates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import sapien

from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import KeyposeCommand, KeyposePolicy
from physmani_ms.experts.base import CLOSED, OPEN
from physmani_ms.experts.planning import ArmPlanner, angle_between

GRIP_STEPS = 6
"""Control steps the arm holds after a gripper change before the keypose counts as reached (the
experts' ``grip``)."""


@dataclass
class _EnvLoop:
    """One env's place in the loop."""

    target: np.ndarray  # [7] rad, the arm's current joint target
    gripper: float = OPEN
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # rows still to execute
    arrival_gripper: float | None = None  # gripper command once the path is executed
    hold_steps: int = 0  # steps left holding a gripper change
    reached: bool = True  # the last keypose is reached (the first query is at step 0)
    since_query: int = 0
    pending: tuple[int, KeyposeCommand] | None = None  # (step it arrives, keypose)
    done: bool = False
    # the record
    success: bool = False
    steps: int = 0
    decision_steps: list[int] = field(default_factory=list)
    charged_latency_steps: list[int] = field(default_factory=list)
    measured_latency_ms: list[float] = field(default_factory=list)
    planning_s: float = 0.0
    planning_failures: int = 0

    def wants_query(self, query_every: int) -> bool:
        return not self.done and self.pending is None and (self.reached or self.since_query >= query_every)

    def action(self) -> np.ndarray:
        """This step's ``pd_joint_pos`` action [8]; advances the path and the gripper hold."""
        if len(self.path):
            self.target, self.path = self.path[0], self.path[1:]
            if not len(self.path):
                self.arrive()
        elif self.hold_steps:
            self.hold_steps -= 1
            self.reached = self.hold_steps == 0
        return np.concatenate([self.target, [self.gripper]]).astype(np.float32)

    def arrive(self) -> None:
        """The keypose's path is executed: apply its gripper command (then hold for
        :data:`GRIP_STEPS`), or, with no change, count the keypose reached."""
        if self.arrival_gripper is not None and self.arrival_gripper != self.gripper:
            self.gripper, self.hold_steps = self.arrival_gripper, GRIP_STEPS
        else:
            self.reached = True
        self.arrival_gripper = None

    def record(self, env_id: str, seed: int) -> dict:
        failure = "" if self.success else "task not solved"
        if not self.success and self.planning_failures:
            failure += f" ({self.planning_failures} planning failures)"
        return dict(env_id=env_id, seed=seed, success=self.success, steps=self.steps, failure=failure,
                    decision_steps=self.decision_steps, charged_latency_steps=self.charged_latency_steps,
                    measured_latency_ms=[round(ms, 3) for ms in self.measured_latency_ms],
                    planning_s=round(self.planning_s, 3), planning_failures=self.planning_failures)


AT_GOAL = 1e-3
"""m + rad: a keypose this close to the TCP pose of the current joint target is already reached."""
PATH_END = 5e-3
"""m + rad: how close a planned path's last row must put the TCP to the keypose (mplib's screw
motion can stop short where the line leaves the reachable set)."""


def plan_to(planner: ArmPlanner, start: np.ndarray, pose: np.ndarray) -> np.ndarray | None:
    """Joint rows [n, 7] from joint target ``start`` [7] to TCP pose ``pose`` [7] (world p +
    wxyz q): none if ``start`` is there already (:data:`AT_GOAL`), else a screw motion, else
    RRT-Connect, whichever ends at the pose (:data:`PATH_END`); ``None`` if neither does."""
    goal = sapien.Pose(p=pose[:3], q=pose[3:])
    if _distance(planner.tcp_pose(start), goal) < AT_GOAL:
        return np.zeros((0, 7))
    for plan in (planner.plan_screw, planner.plan_rrt):
        path = plan(goal, start)
        if path is not None and _distance(planner.tcp_pose(path.positions[-1]), goal) < PATH_END:
            return path.positions
    return None


def _distance(a: sapien.Pose, b: sapien.Pose) -> float:
    """Position distance (m) plus rotation angle (rad) between two poses."""
    return float(np.linalg.norm(a.p - b.p)) + angle_between(a.q, b.q)


def run_keypose_episodes(env, policy: KeyposePolicy, env_id: str, seeds: list[int], query_every: int,
                         latency: Latency, observer=None) -> list[dict]:
    """Reset the N envs of ``env`` with ``seeds`` (one each) and run ``policy`` in the closed
    loop until every env has succeeded or truncated; one record per env (see ``_EnvLoop.record``).

    ``observer``: an env of the same id and kwargs in the policy's (rendered) obs mode. ``env``
    then steps in ``state`` mode and is rendered only when the policy is queried: the observer is
    reset with the same seeds (the scene's colours are drawn at reset), set to ``env``'s state
    and observed. Without it, the policy gets ``env``'s own observation."""
    task = env.unwrapped
    n = task.num_envs
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} envs; give one seed per env")
    obs, _ = env.reset(seed=seeds if n > 1 else seeds[0])
    if observer is not None:
        observer.reset(seed=seeds if n > 1 else seeds[0])
    policy.reset(seeds, env_id)
    planner = ArmPlanner(task)
    qpos = task.agent.robot.get_qpos()[:, :7].cpu().numpy().astype(np.float64)
    loops = [_EnvLoop(target=qpos[i].copy()) for i in range(n)]
    step = 0

    def observation(obs):
        if observer is None:
            return obs
        observer.unwrapped.set_state_dict(task.get_state_dict())
        return observer.unwrapped.get_obs()

    while not all(loop.done for loop in loops):
        asking = [i for i, loop in enumerate(loops) if loop.wants_query(query_every)]
        if policy.observes_every_step:  # rendered every step; the world model's time is not charged
            obs = observation(obs)
            policy.observe(task, obs, step)
        if asking:
            start = time.perf_counter()
            if not policy.observes_every_step:
                obs = observation(obs)
            commands = policy.query(task, obs, asking)
            wall = time.perf_counter() - start
            delay = latency.steps(wall, task.control_timestep)
            for i, command in zip(asking, commands):
                loop = loops[i]
                loop.pending, loop.since_query, loop.reached = (step + delay, command), 0, False
                loop.decision_steps.append(step)
                loop.charged_latency_steps.append(delay)
                loop.measured_latency_ms.append(1000 * wall)  # the batched query's wall time, as charged
        for loop in loops:
            if loop.pending is not None and step >= loop.pending[0]:
                _start_keypose(loop, planner, loop.pending[1])
        actions = np.stack([loop.action() for loop in loops])
        obs, _, _, truncated, info = env.step(actions if n > 1 else actions[0])
        step += 1
        success = np.asarray(info["success"].cpu()).reshape(n)
        truncated = np.asarray(truncated.cpu() if hasattr(truncated, "cpu") else truncated).reshape(n)
        for i, loop in enumerate(loops):
            if loop.done:
                continue
            loop.since_query += 1
            loop.steps = step
            loop.success = bool(success[i])
            loop.done = loop.success or bool(truncated[i])
    return [loop.record(env_id, seed) for loop, seed in zip(loops, seeds)]


def _start_keypose(loop: _EnvLoop, planner: ArmPlanner, command: KeyposeCommand) -> None:
    loop.pending = None
    arrival = OPEN if command.gripper_open else CLOSED
    if command.pose is None:
        loop.path, loop.arrival_gripper = np.zeros((0, 7)), arrival
        loop.arrive()
        return
    start = time.perf_counter()
    rows = plan_to(planner, loop.target, np.asarray(command.pose, dtype=np.float64))
    loop.planning_s += time.perf_counter() - start
    if rows is None:
        loop.planning_failures += 1
        loop.path, loop.arrival_gripper = np.zeros((0, 7)), None  # hold; re-query after query_every
        return
    loop.path, loop.arrival_gripper = rows, arrival
    if not len(rows):
        loop.arrive()
