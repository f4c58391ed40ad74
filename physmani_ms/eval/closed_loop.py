"""The closed loop of a timed policy: query on schedule, wait out the latency, execute on time.

Steps, offsets, frames and units are those of ``physmani_ms/actions.py``. Per env, with t steps taken:
- **Query** at t = 0, q, 2q, ... for ``query_every`` q; in the ``keypose`` protocol also at the
  step a keypose is reached (its path executed).
- **Latency**: a command queried at t arrives at ``t + latency.steps(...)`` (``latency.py``); the
  previous command keeps executing until then, and the new one's past waypoints are skipped.
  Past a command's last waypoint the arm holds.
- **chunk**: the waypoint of step t + 1 is commanded through the experts' damped-least-squares
  IK, seeded with the previous joint target so that one step's small move stays on its branch.
  Where that IK fails, would move a joint too fast in one step
  (:data:`ONE_STEP_REACH`) or would touch the planner's table clearance, the waypoint is
  planned to instead (``ArmPlanner``: a screw motion, else RRT-Connect, retimed by TOPP-RA), as
  soon as the joint limits allow; tracking resumes with the waypoint after its arrival. A newer
  command ends a planned segment.
- **keypose**: the pose is planned to as the command arrives (unless it is the one already
  being executed), retimed to arrive at its step and not before; its gripper command applies at
  arrival, and the arm then holds the pose until the next command.
- A planning failure holds the arm until the next command and is counted, never raised.

Batched: ``env`` may hold N envs (the GPU sim); each env keeps its own command, path and record,
and all step together (an idle env sends its hold row). IK and planning run per env on CPU. An
env's episode ends at its first success (ManiSkill's ``success_once``) or when it truncates.

Each record (:meth:`_EnvLoop.record`) counts the planned segments, the late arrivals (a planned
segment or keypose that arrives after its step) and their steps late, and the IK error of the
commanded pose against its waypoint; ``failure`` classifies an unsolved episode as ``planning
failure``, else ``late arrival``, else ``task not solved in time``. It measures the reach too:
the distance (mm) from the TCP to the origin of the body to grasp (the first of the task's
:data:`~physmani_ms.data.bodies.BODIES`; Push Button's button, which is pushed) at the
step an action is sent: ``grasp_miss_mm`` at the first action that commands the gripper closed
(None if none does), and ``closest_mm``, its least value up to and including that action (over
the whole episode if none closes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import sapien
import torch

from physmani_ms.actions import TimedAction, proprio_rows
from physmani_ms.data.bodies import BODIES, task_name
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import TimedPolicy
from physmani_ms.experts.base import CLOSED, OPEN
from physmani_ms.experts.planning import (JOINT_VELOCITY_LIMITS, PANDA_MAX_JOINT_VELOCITY, ArmPlanner, JointPath,
                                         angle_between)

ONE_STEP_REACH = 3.0 * PANDA_MAX_JOINT_VELOCITY
"""rad/s: an IK solution that moves any joint faster than this in one control step is planned to.
The experts' tracking of fast targets commands up to 2.1x the Panda's limits in a step (Beat the
Buzz High, seed 1), which the joint PD follows; a jump to another branch of the arm's redundancy
moves a joint by a radian or more."""
AT_GOAL = 1e-3
"""m + rad: a pose this close to the TCP pose of the current joint target is already reached."""
PATH_END = 5e-3
"""m + rad: how close a planned path's last row must put the TCP to its pose (mplib's screw
motion can stop short where the line leaves the reachable set)."""
CATCH_UP_PLANS = 3
"""Plans a chunk's catch-up may try (each to a later waypoint) before it settles for a late one."""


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


@dataclass
class _EnvLoop:
    """One env's place in the loop (``t`` below: the steps taken so far)."""

    action_kind: str
    planner: ArmPlanner
    target: np.ndarray  # [7] rad, the arm's current joint target
    gripper: float = OPEN
    command: TimedAction | None = None
    due: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # the command's absolute steps
    pending: list[tuple[int, int, TimedAction]] = field(default_factory=list)  # (arrives, queried, action)
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # planned rows still to execute
    path_gripper: float | None = None  # gripper command once the path is executed
    arrived: bool = False  # keypose: reached at this step, so query
    done: bool = False
    # the record
    success: bool = False
    steps: int = 0
    decision_steps: list[int] = field(default_factory=list)
    charged_latency_steps: list[int] = field(default_factory=list)
    measured_latency_ms: list[float] = field(default_factory=list)
    planning_s: float = 0.0
    executor_s: float = 0.0
    planning_failures: int = 0
    planned_segments: int = 0
    late_arrivals: int = 0
    late_steps: int = 0
    ik_error_mm: list[float] = field(default_factory=list)
    ik_error_deg: list[float] = field(default_factory=list)
    closest_mm: float | None = None
    grasp_miss_mm: float | None = None

    def reach(self, distance_m: float, closing: bool) -> None:
        """The TCP's distance to the body to grasp as an action is sent, and whether that action
        commands the gripper closed; kept up to the first that does (see the module docstring)."""
        if self.grasp_miss_mm is not None:
            return
        mm = 1000 * distance_m
        self.closest_mm = mm if self.closest_mm is None else min(self.closest_mm, mm)
        if closing:
            self.grasp_miss_mm = mm

    def wants_query(self, t: int, query_every: int) -> bool:
        return not self.done and (t % query_every == 0 or self.arrived)

    def queried(self, t: int, arrives: int, action: TimedAction, wall_s: float) -> None:
        self.pending.append((arrives, t, action))
        self.arrived = False
        self.decision_steps.append(t)
        self.charged_latency_steps.append(arrives - t)
        self.measured_latency_ms.append(1000 * wall_s)  # the batched query's wall time, as charged

    def deliver(self, t: int) -> None:
        """Make the newest command that has arrived by ``t`` the one executed."""
        arrived = [p for p in self.pending if p[0] <= t]
        if not arrived:
            return
        _, queried, action = max(arrived, key=lambda p: p[1])
        self.pending = [p for p in self.pending if p[1] > queried]
        due = queried + action.offsets
        if self.action_kind == "keypose" and self._same_keypose(action, due):
            return
        self.command, self.due = action, due
        self.path, self.path_gripper = np.zeros((0, 7)), None
        if self.action_kind == "keypose" and len(action):
            self._plan(t, action.poses[0], int(due[0]), _gripper(action.gripper_open[0]))

    def _same_keypose(self, action: TimedAction, due: np.ndarray) -> bool:
        current = self.command
        return (current is not None and len(action) == len(current) and np.array_equal(due, self.due)
                and np.allclose(action.poses, current.poses) and np.array_equal(action.gripper_open, current.gripper_open))

    def action(self, t: int) -> np.ndarray:
        """The ``pd_joint_pos`` action [8] of step ``t + 1``."""
        if not len(self.path) and self.action_kind == "chunk":
            self._track(t)
        gripper = self.gripper
        if len(self.path):
            self.target, self.path = self.path[0], self.path[1:]
            if not len(self.path):  # arrived with this step: the gripper command changes from the next one
                self.arrived = self.action_kind == "keypose"
                if self.path_gripper is not None:
                    self.gripper, self.path_gripper = self.path_gripper, None
        return np.concatenate([self.target, [gripper]]).astype(np.float32)

    def _track(self, t: int) -> None:
        """Command the chunk's waypoint of step ``t + 1`` by one IK step, or plan to it."""
        index = np.flatnonzero(self.due == t + 1)
        if self.command is None or not len(index):
            return  # before the first command, or past the last waypoint: hold
        pose, gripper = self.command.poses[index[0]], _gripper(self.command.gripper_open[index[0]])
        goal = sapien.Pose(p=pose[:3], q=pose[3:])
        qpos = self.planner.ik(goal, self.target)
        dt = self.planner.dt
        if (qpos is None or np.any(np.abs(qpos - self.target) > ONE_STEP_REACH * dt)
                or self.planner.hits_table(qpos)):
            self._catch_up(t, index[0])
            return
        reached = self.planner.tcp_pose(qpos)
        self.ik_error_mm.append(1000 * float(np.linalg.norm(reached.p - goal.p)))
        self.ik_error_deg.append(float(np.degrees(angle_between(reached.q, goal.q))))
        self.target, self.gripper = qpos, gripper  # this step's own gripper command

    def _catch_up(self, t: int, first: int) -> None:
        """Plan to the first waypoint from index ``first`` on that a path can reach by its step
        (judged by its IK solution's joint distance at :data:`JOINT_VELOCITY_LIMITS`, then by the
        planned path itself, at most :data:`CATCH_UP_PLANS` plans), retimed to arrive then; where
        none can, to the chunk's last waypoint, as soon as the joint limits allow."""
        poses, due, grippers = self.command.poses, self.due, self.command.gripper_open
        seed, plans = self.target, 0
        for i in range(first, len(due)):
            goal = self.planner.ik(sapien.Pose(p=poses[i, :3], q=poses[i, 3:]), seed)
            if goal is None:
                continue
            seed = goal
            fastest = np.max(np.abs(goal - self.target) / JOINT_VELOCITY_LIMITS) / self.planner.dt
            if fastest > due[i] - t:
                continue
            if self._plan(t, poses[i], int(due[i]), _gripper(grippers[i]), keep_late=False):
                return
            plans += 1
            if plans == CATCH_UP_PLANS:
                break
        self._plan(t, poses[-1], int(due[-1]), _gripper(grippers[-1]))

    def _plan(self, t: int, pose: np.ndarray, due: int, gripper: float,
              keep_late: bool = True) -> bool:
        """Plan from the current target to ``pose`` for step ``due``: the path is executed from
        step t + 1, slowed to end exactly at ``due`` where it would be early, and ``gripper`` is
        commanded from the step after its last row. A path that would arrive late is kept (and
        counted) only if ``keep_late``. Returns whether a path was taken; a planning failure
        holds the arm until the next command."""
        start = time.perf_counter()
        rows = plan_to(self.planner, self.target, np.asarray(pose, dtype=np.float64))
        self.planning_s += time.perf_counter() - start
        if rows is None:
            if keep_late:
                self.planned_segments += 1
                self.planning_failures += 1
                self.command, self.due = None, np.zeros(0, dtype=np.int64)
            return False
        available = due - t
        if len(rows) < available:
            rows = np.tile(self.target, (available, 1)) if not len(rows) else JointPath(rows).resampled(available).positions
        if not len(rows):
            rows = self.target[None]  # already there and due: one step holding it, then the gripper
        late = t + len(rows) - due
        if late > 0 and not keep_late:
            return False
        self.planned_segments += 1
        if late > 0:
            self.late_arrivals += 1
            self.late_steps += late
        self.path, self.path_gripper = rows, gripper
        return True

    def record(self, env_id: str, seed: int) -> dict:
        if self.success:
            failure = ""
        elif self.planning_failures:
            failure = "planning failure"
        elif self.late_arrivals:
            failure = "late arrival"
        else:
            failure = "task not solved in time"
        quantiles = lambda xs: [round(float(q), 3) for q in np.percentile(xs, [50, 95, 100])] if xs else []  # noqa: E731
        return dict(env_id=env_id, seed=seed, success=self.success, steps=self.steps, failure=failure,
                    decision_steps=self.decision_steps, charged_latency_steps=self.charged_latency_steps,
                    measured_latency_ms=[round(ms, 3) for ms in self.measured_latency_ms],
                    planning_s=round(self.planning_s, 3), planning_failures=self.planning_failures,
                    planned_segments=self.planned_segments, late_arrivals=self.late_arrivals,
                    late_steps=self.late_steps, ik_steps=len(self.ik_error_mm),
                    closest_mm=_rounded(self.closest_mm), grasp_miss_mm=_rounded(self.grasp_miss_mm),
                    ik_error_mm=quantiles(self.ik_error_mm), ik_error_deg=quantiles(self.ik_error_deg),
                    executor_ms_per_step=round(1000 * self.executor_s / max(1, self.steps), 3))


def _rounded(mm: float | None) -> float | None:
    return None if mm is None else round(mm, 1)


def _gripper(gripper_open) -> float:
    return OPEN if bool(gripper_open) else CLOSED


def run_closed_loop(env, policy: TimedPolicy, env_id: str, seeds: list[int], query_every: int,
                 latency: Latency, observer=None, stop_at: int | None = None) -> list[dict]:
    """Reset the N envs of ``env`` with ``seeds`` (one each) and run ``policy`` in the closed
    loop until every env has succeeded or truncated, or ``stop_at`` steps are taken (the
    policy's part of a DAgger episode, ``data/dagger.py``); one record per env (see
    ``_EnvLoop.record``).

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
    grasped = getattr(task, BODIES[task_name(env_id)][0])
    qpos = task.agent.robot.get_qpos()[:, :7].cpu().numpy().astype(np.float64)
    loops = [_EnvLoop(policy.action, planner, target=qpos[i].copy()) for i in range(n)]
    proprio = [_proprio(task)]  # [N, 8] after each step taken
    step = 0

    def observation(obs):
        if observer is None:
            return obs
        observer.unwrapped.set_state_dict(task.get_state_dict())
        return observer.unwrapped.get_obs()

    while not all(loop.done for loop in loops) and (stop_at is None or step < stop_at):
        asking = [i for i, loop in enumerate(loops) if loop.wants_query(step, query_every)]
        if policy.observes_every_step:  # rendered every step; the world model's time is not charged
            obs = observation(obs)
            policy.observe(task, obs, step)
        if asking:
            start = time.perf_counter()
            if not policy.observes_every_step:
                obs = observation(obs)
            history = np.stack([proprio[s] for s in proprio_rows(step, query_every)], axis=1)[asking]
            actions = policy.query(task, obs, asking, step, history)
            wall = time.perf_counter() - start
            delay = latency.steps(wall, task.control_timestep)
            for i, action in zip(asking, actions):
                loops[i].queried(step, step + delay, action, wall)
        rows = []
        for loop in loops:
            start, planning = time.perf_counter(), loop.planning_s
            loop.deliver(step)
            rows.append(loop.action(step))
            loop.executor_s += time.perf_counter() - start - (loop.planning_s - planning)
        reach = torch.linalg.norm(task.agent.tcp_pose.p - grasped.pose.p, dim=-1).cpu().numpy()
        for loop, row, distance in zip(loops, rows, reach):
            if not loop.done:
                loop.reach(float(distance), bool(row[-1] == CLOSED))
        obs, _, _, truncated, info = env.step(np.stack(rows) if n > 1 else rows[0])
        step += 1
        proprio.append(_proprio(task))
        success = np.asarray(info["success"].cpu()).reshape(n)
        truncated = np.asarray(truncated.cpu() if hasattr(truncated, "cpu") else truncated).reshape(n)
        for i, loop in enumerate(loops):
            if loop.done:
                continue
            loop.steps = step
            loop.success = bool(success[i])
            loop.done = loop.success or bool(truncated[i])
    return [dict(loop.record(env_id, seed), **policy.record_extras(i)) for i, (loop, seed) in enumerate(zip(loops, seeds))]


def _proprio(task) -> np.ndarray:
    """[N, 8]: each env's TCP pose (world p xyz, q wxyz) and finger opening (m) now."""
    qpos = task.agent.robot.get_qpos()
    opening = (qpos[:, 7] + qpos[:, 8])[:, None]
    return torch.cat([task.agent.tcp_pose.raw_pose, opening], dim=1).cpu().numpy().astype(np.float32)
