"""The scripted-expert base: privileged prediction of the moving fixture, motion primitives
(RRT-Connect, screw, tracking) executed in ``pd_joint_pos`` at the env's 20 Hz, and keypose
recording.

Conventions
- One env, ``num_envs == 1`` (the CPU sim); ``obs_mode`` may be anything, the expert reads the
  true state from ``env.unwrapped``. Poses are world-frame ``sapien.Pose`` of the TCP (metres,
  wxyz). Times are the task's sim clock ``sim_time`` (seconds; one step is 50 ms).
- Actions are ``[7 arm joint targets (rad), gripper]`` with gripper +1 open and -1 closed
  (``pd_joint_pos``, ManiSkill's normalised gripper command).
- A :class:`Keypose` is recorded at the step at which the expert reaches it: ``step`` is the
  number of env steps taken so far, ``tcp_pose`` the TCP's actual pose there, and
  ``gripper_open`` the gripper command from then on.
- Every action sent is kept in :attr:`ExpertOutcome.actions` ``[steps, 8]``: row ``s - 1`` is
  the action of env step ``s``, the one that takes the env from ``s - 1`` to ``s`` steps taken.
- A planning failure raises :class:`PlanningFailed` inside :meth:`Expert.solve`;
  :meth:`Expert.run` turns it, and the end of the episode, into a failed :class:`ExpertOutcome`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import sapien
import torch

from physmani_ms.experts.planning import PANDA_MAX_JOINT_VELOCITY, ArmPlanner, JointPath
from physmani_ms.tasks.base import PhysManiEnv, RotatingPhysManiEnv

OPEN, CLOSED = 1.0, -1.0

FIXTURE_POINT_RADIUS = 0.02
"""m, the clearance of a planned path from each point of :meth:`Expert.fixture_points`."""

BRANCH_JUMP = 2.0
"""Joint speed, as a multiple of the Panda's limits, beyond which consecutive IK solutions of
a moving pose count as a jump to another branch of the arm's redundancy, not a motion."""

TRACKING_LEAD = 0.1
"""Seconds ahead of the next control step at which tracking aims: the lag of the Panda's joint
PD (damping / stiffness = 100 / 1000 s) on a target moving at constant velocity."""


@dataclass
class Keypose:
    """A pose the expert plans through: reached at env step ``step``, TCP pose ``tcp_pose``
    [7] (world p xyz + q wxyz), gripper commanded open (True) or closed from then on."""

    step: int
    tcp_pose: np.ndarray
    gripper_open: bool


@dataclass
class ExpertOutcome:
    success: bool
    steps: int
    keyposes: list[Keypose] = field(default_factory=list)
    failure: str = ""  # empty on success; else why: a planning failure or the episode's end
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))  # [steps, 8], see the module docstring


@dataclass
class Meeting:
    """One way for :meth:`Expert.intercept` to meet a moving target: the moving TCP pose
    ``pose_at(t)`` to arrive at, moving poses ``also`` that must be reachable once the
    follow-up motion is done, and optionally that motion itself: ``follow_up(arrival)`` is the
    moving TCP pose the arm will follow after arriving at time ``arrival``, which must be
    reachable throughout: for ``follow_up_time`` seconds (default: the intercept's ``then``)."""

    pose_at: Callable[[float], sapien.Pose]
    also: tuple[Callable[[float], sapien.Pose], ...] = ()
    follow_up: Callable[[float], Callable[[float], sapien.Pose]] | None = None
    follow_up_time: float | None = None


class PlanningFailed(Exception):
    """No path (or no IK solution) within the planning budget; ends the episode as a failure."""


class EpisodeOver(Exception):
    """The env terminated or truncated the episode while the expert was still acting."""


class Expert:
    """Base of the per-task-group experts. Subclasses implement :meth:`solve` with the
    primitives below; ``env_names`` are the task names (``PhysMani{name}[High]-v1``) served."""

    env_names: tuple[str, ...] = ()
    settle_steps: int = 10  # steps held after the script, for released objects to come to rest
    max_wait: float = 3.0  # s an intercept may wait for a reachable meeting point

    def __init__(self, env):
        self.env = env
        self.task: PhysManiEnv = env.unwrapped
        if self.task.num_envs != 1:
            raise ValueError(f"experts run one env at a time; got num_envs={self.task.num_envs}")
        if self.task.control_mode != "pd_joint_pos":
            raise ValueError(f"experts act in control_mode 'pd_joint_pos'; got {self.task.control_mode!r}")
        self.arm = ArmPlanner(self.task)
        self.dt = self.task.control_timestep
        self.actions: list[np.ndarray] = []  # every action sent (see the module docstring); run() starts it afresh

    # ------------------------------------------------------------------ episode
    def run(self) -> ExpertOutcome:
        """Act from the env's current state (freshly reset, or where a DAgger policy prefix left
        it: ``data/dagger.py``) until the script ends, then settle. Steps (the outcome's and its
        keyposes') count from this call."""
        self.steps, self.keyposes, self.success, self.actions = 0, [], False, []
        self.gripper = OPEN
        self.target = self.qpos()
        failure = ""
        try:
            self.solve()
            self.hold(self.settle_steps, until_success=True)
        except PlanningFailed as err:
            failure = f"planning failed: {err}"
        except EpisodeOver as err:
            failure = str(err)
        if not self.success and not failure:
            failure = "task not solved"
        return ExpertOutcome(self.success, self.steps, self.keyposes, "" if self.success else failure,
                             np.asarray(self.actions, dtype=np.float64).reshape(-1, 8))

    def solve(self) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ state
    @property
    def now(self) -> float:
        return float(self.task.sim_time[0])

    def qpos(self) -> np.ndarray:
        return self.task.agent.robot.get_qpos()[0, :7].cpu().numpy().astype(np.float64)

    def tcp_pose(self) -> sapien.Pose:
        raw = self.task.agent.tcp_pose.raw_pose[0].cpu().numpy()
        return sapien.Pose(p=raw[:3], q=raw[3:])

    def turn_rate(self) -> float:
        """The turntable's signed yaw rate now (rad/s, positive anticlockwise); rotating tasks."""
        return float(self.task.fixture_yaw_at(torch.tensor([self.now]))[1][0])

    def on_carrier(self, pose: sapien.Pose) -> Callable[[float], sapien.Pose]:
        """The future of ``pose``, rigidly attached to the moving fixture's carrier now: a
        function of sim time ``t`` from the closed-form motion law (the expert's privileged
        prediction)."""
        task = self.task
        ref = torch.tensor([self.now])
        if isinstance(task, RotatingPhysManiEnv):
            yaw_ref = float(task.fixture_yaw_at(ref)[0][0])
            axis = task.fixture_center[0].cpu().numpy()

            def at(t: float) -> sapien.Pose:
                yaw = float(task.fixture_yaw_at(torch.tensor([t]))[0][0])
                turn = sapien.Pose(q=yaw_quat(yaw - yaw_ref))
                return sapien.Pose(p=axis) * turn * sapien.Pose(p=-axis) * pose
        else:
            offset_ref = task.fixture_offset_at(ref)[0][0].cpu().numpy()

            def at(t: float) -> sapien.Pose:
                offset = task.fixture_offset_at(torch.tensor([t]))[0][0].cpu().numpy()
                return sapien.Pose(p=offset - offset_ref) * pose
        return at

    def fixture_points(self, t: float) -> np.ndarray | None:
        """World points [m, 3] covering the moving fixture at sim time ``t``, each a sphere of
        ``FIXTURE_POINT_RADIUS``, against which planned paths are checked in time; ``None``
        (the default): paths are not checked against the fixture."""
        return None

    def clear_of_fixture(self, positions: np.ndarray, start: float) -> bool:
        """Does a joint path [n, 7] begun at sim time ``start`` keep the arm and what it holds
        off the moving fixture? Row ``k`` is checked against the fixture at the time the arm
        gets there: ``TRACKING_LEAD`` after the step that commands it."""
        times = start + (np.arange(len(positions)) + 1) * self.dt + TRACKING_LEAD
        first = self.fixture_points(times[0])
        if first is None:
            return True
        points = [first] + [self.fixture_points(t) for t in times[1:]]
        return (self.arm.clear_of(positions, points.__getitem__, FIXTURE_POINT_RADIUS)
                and all(self.held_clear_of(self.arm.tcp_pose(row), pts) for row, pts in zip(positions, points)))

    def held_clear_of(self, tcp: sapien.Pose, points: np.ndarray) -> bool:
        """Does what the gripper holds, with the TCP at ``tcp``, keep ``FIXTURE_POINT_RADIUS``
        off each of ``points`` [m, 3]? The default holds nothing."""
        return True

    def clear_delay(self, positions: np.ndarray, start: float, max_wait: float | None = None) -> float | None:
        """The shortest delay, in 0.25 s steps below ``max_wait`` (default :attr:`max_wait`),
        after sim time ``start`` at which a joint path [n, 7] begun would keep off the moving
        fixture; ``None`` if there is none."""
        max_wait = self.max_wait if max_wait is None else max_wait
        return next((float(wait) for wait in np.arange(0.0, max_wait, 0.25)
                     if self.clear_of_fixture(positions, start + wait)), None)

    def wait_until_clear(self, positions: np.ndarray) -> None:
        """Hold still until a joint path [n, 7] started then keeps off the moving fixture."""
        wait = self.clear_delay(positions, self.now)
        if wait is None:
            raise PlanningFailed(f"the moving fixture stays in the path's way for {self.max_wait} s")
        self.hold(int(round(wait / self.dt)))

    # ------------------------------------------------------------------ primitives
    def step(self, arm_target: np.ndarray) -> None:
        self.target = arm_target
        action = np.concatenate([arm_target, [self.gripper]]).astype(np.float32)
        self.actions.append(action)
        _, _, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.success = bool(info["success"][0])
        if bool(terminated) and not self.success:
            raise EpisodeOver(f"episode terminated at step {self.steps}")
        if bool(truncated):
            raise EpisodeOver(f"episode truncated at step {self.steps}")

    def follow(self, path: JointPath) -> None:
        for row in path.positions:
            self.step(row)

    def move_rrt(self, pose: sapien.Pose) -> None:
        """Collision-aware RRT-Connect move to ``pose``, retimed by TOPP-RA, then a keypose."""
        self.follow(self.plan_rrt(pose))
        self.record_keypose()

    def plan_rrt(self, pose: sapien.Pose) -> JointPath:
        path = self.arm.plan_rrt(pose, self.qpos())
        if path is None:
            raise PlanningFailed(f"RRT-Connect found no path to {np.round(pose.p, 3).tolist()}")
        return path

    def move_screw(self, pose: sapien.Pose) -> None:
        """Straight TCP move (screw motion) to ``pose``, retimed by TOPP-RA, then a keypose.
        Where the straight line leaves the reachable set, RRT-Connect plans the move instead."""
        path = self.arm.plan_screw(pose, self.qpos()) or self.plan_rrt(pose)
        self.follow(path)
        self.record_keypose()

    def track(self, pose_at: Callable[[float], sapien.Pose], steps: int, ramp: int = 4) -> None:
        """Follow a moving TCP pose ``pose_at(t)`` (t: sim time) for ``steps`` control steps by
        IK at each step, aiming ``TRACKING_LEAD`` ahead; the first ``ramp`` steps blend from the
        current command, so the arm picks up speed without a jump."""
        start = self.arm.tcp_pose(self.target)
        for k in range(steps):
            goal = pose_at(self.now + self.dt + TRACKING_LEAD)
            alpha = min(1.0, (k + 1) / ramp)
            goal = _interpolate(start, goal, alpha)
            qpos = self.arm.ik(goal, self.target)
            if qpos is None:
                raise PlanningFailed(f"no IK solution while tracking {np.round(goal.p, 3).tolist()}")
            self.step(qpos)

    def intercept(self, meetings: Meeting | tuple[Meeting, ...], hover: float, then: float = 0.0,
                  descend: bool = True, iterations: int = 3, max_wait: float | None = None) -> int:
        """Move by RRT-Connect to ``hover`` (:meth:`back_off`) from where a meeting's moving
        ``pose_at`` will be when the arm gets there, such that the hover pose (and ``pose_at``
        itself, if the arm will ``descend`` onto it) stays reachable for ``then`` seconds after
        arrival and the meeting's ``also`` poses are reachable at the end of that. The arrival
        time is the planned path's duration (fixed-point iteration from a 1 s guess). Where no
        meeting (tried in order) is reachable, the arm waits in 0.25 s steps, up to ``max_wait``
        (default :attr:`max_wait`), for a later one. Returns the index of the meeting taken."""
        meetings = (meetings,) if isinstance(meetings, Meeting) else meetings
        max_wait = self.max_wait if max_wait is None else max_wait
        for wait in np.arange(0.0, max_wait, 0.25):
            for index, meeting in enumerate(meetings):
                path = self._meeting_path(meeting, hover, then, descend, iterations, self.now + wait)
                if path is not None:
                    self.hold(int(round(wait / self.dt)))
                    self.follow(path)
                    self.record_keypose()
                    return index
        raise PlanningFailed(f"no reachable meeting point within {max_wait} s")

    def _meeting_path(self, meeting: Meeting, hover, then, descend, iterations, depart) -> JointPath | None:
        arrival, path = depart + 1.0, None
        for _ in range(iterations):
            path = self.arm.plan_rrt(self.back_off(meeting.pose_at(arrival), hover), self.qpos())
            if path is None:
                return None
            arrival = depart + path.num_steps * self.dt
        if not self.clear_of_fixture(path.positions, depart):
            return None
        window = np.linspace(arrival, arrival + then, 5 if then > 0 else 1)
        checks = ([(meeting.pose_at, hover, window)] + [(meeting.pose_at, 0.0, window)] * descend
                  + [(other, 0.0, window[-1:]) for other in meeting.also])
        if not self._reachable(checks, path.positions[-1]):
            return None
        follow_up_time = then if meeting.follow_up_time is None else meeting.follow_up_time
        if meeting.follow_up is not None and not self._followable(
                meeting.follow_up(arrival), np.arange(arrival, arrival + follow_up_time + 1e-9, 2 * self.dt),
                path.positions[-1]):
            return None
        return path

    def _reachable(self, checks, seed: np.ndarray) -> bool:
        """Can IK follow each ``(pose_at, distance, times)`` of ``checks``, ``pose_at`` backed
        off by the distance at those times, going on from ``seed``?"""
        return all(self._followable(lambda t, pose_at=pose_at, distance=distance: self.back_off(pose_at(t), distance),
                                    times, seed, bounded=False)
                   for pose_at, distance, times in checks)

    def _followable(self, pose_at: Callable[[float], sapien.Pose], times: np.ndarray, seed: np.ndarray,
                    bounded: bool = True) -> bool:
        """Can IK follow the moving pose ``pose_at`` through ``times``, going on from ``seed``?
        ``bounded``: also without jumping to another branch of the arm's redundancy on the way
        (a joint faster than ``BRANCH_JUMP`` times the Panda's limit between consecutive times)."""
        qpos, before = seed, None
        for t in times:
            nxt = self.arm.ik(pose_at(t), qpos)
            if nxt is None:
                return False
            if bounded and before is not None and np.any(
                    np.abs(nxt - qpos) > BRANCH_JUMP * PANDA_MAX_JOINT_VELOCITY * (t - before)):
                return False
            qpos, before = nxt, t
        return True

    def back_off(self, pose: sapien.Pose, distance: float) -> sapien.Pose:
        """The hover pose ``distance`` metres away from ``pose`` that :meth:`intercept` arrives
        at and :meth:`descend_onto` descends from: straight above it (world z) by default."""
        return lifted(pose, distance)

    def closing_in(self, pose_at: Callable[[float], sapien.Pose], hover: float, start: float,
                   duration: float) -> Callable[[float], sapien.Pose]:
        """The moving pose ``hover`` away from the moving ``pose_at`` (:meth:`back_off`) at sim
        time ``start``, closing in on it at constant speed to reach it ``duration`` s later."""
        return lambda t: self.back_off(pose_at(t), hover * max(0.0, 1.0 - (t - start) / duration))

    def descend_onto(self, pose_at: Callable[[float], sapien.Pose], hover: float, duration: float) -> None:
        """From ``hover`` away from the moving ``pose_at``, track :meth:`closing_in` from now
        for ``duration`` seconds, then a keypose."""
        self.track(self.closing_in(pose_at, hover, self.now, duration), int(round(duration / self.dt)) + 2)
        self.record_keypose()

    def grip(self, state: float, steps: int = 6, pose_at: Callable[[float], sapien.Pose] | None = None) -> None:
        """Open or close the gripper over ``steps`` steps, holding still or tracking ``pose_at``;
        the keypose is recorded where the command changes."""
        self.gripper = state
        self.record_keypose()
        if pose_at is None:
            self.hold(steps)
        else:
            self.track(pose_at, steps, ramp=1)

    def hold(self, steps: int, until_success: bool = False) -> None:
        for _ in range(steps):
            if until_success and self.success:
                return
            self.step(self.target)

    def record_keypose(self) -> None:
        """Record the current TCP pose and gripper command; a second keypose at the same step
        (a gripper change right where a move ended) replaces the first."""
        pose = self.tcp_pose()
        keypose = Keypose(self.steps, np.concatenate([pose.p, pose.q]), self.gripper == OPEN)
        if self.keyposes and self.keyposes[-1].step == self.steps:
            self.keyposes[-1] = keypose
        else:
            self.keyposes.append(keypose)


def down_pose(p, yaw: float = 0.0, tilt: float = 0.0) -> sapien.Pose:
    """TCP pose at ``p`` pointing down, turned by ``yaw`` (rad) about world z from the rest
    orientation (yaw 0: TCP x along world +x, fingers closing along world y), its approach axis
    tilted by ``tilt`` (rad) from straight down toward the TCP's x axis, which reaches further
    out. The rotation is Rz(yaw) Ry(-tilt) Rx(pi)."""
    rotation = (sapien.Pose(q=yaw_quat(yaw))
                * sapien.Pose(q=[math.cos(tilt / 2), 0.0, -math.sin(tilt / 2), 0.0])
                * sapien.Pose(q=[0.0, 1.0, 0.0, 0.0]))
    return sapien.Pose(p=np.asarray(p, dtype=np.float64), q=rotation.q)


def closing_along(p, direction) -> sapien.Pose:
    """The :func:`down_pose` at ``p`` whose fingers close along the horizontal part of
    ``direction`` [3], with its yaw in [-pi/2, pi/2) (a pinch is the same turned by pi)."""
    yaw = (math.atan2(direction[0], -direction[1]) + math.pi / 2) % math.pi - math.pi / 2
    return down_pose(p, yaw)


def yaw_of(pose: sapien.Pose) -> float:
    """Yaw (rad) of a pose whose z axis is (about) world-vertical."""
    w, _, _, z = pose.q
    return 2 * math.atan2(z, w)


def square_grasp_yaw(object_yaw: float) -> float:
    """The gripper yaw, among those closing on faces of a square cross-section of yaw
    ``object_yaw``, nearest the robot's neutral yaw 0 (in [-pi/4, pi/4])."""
    return (object_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def down_yaw(pose: sapien.Pose) -> float:
    """The ``yaw`` of a (untilted) :func:`down_pose`: 2 atan2(q_y, q_x) for wxyz q."""
    _, x, y, _ = pose.q
    return 2 * math.atan2(y, x)


def lifted(pose: sapien.Pose, dz: float) -> sapien.Pose:
    """``pose`` moved by ``dz`` metres along world z."""
    return sapien.Pose(p=pose.p + np.array([0.0, 0.0, dz]), q=pose.q)


def yaw_quat(yaw: float) -> np.ndarray:
    """wxyz quaternion of a rotation by ``yaw`` (rad) about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _interpolate(a: sapien.Pose, b: sapien.Pose, alpha: float) -> sapien.Pose:
    """Linear in position, spherical-linear in rotation; ``alpha`` in [0, 1]."""
    if alpha >= 1.0:
        return b
    qa, qb = np.asarray(a.q, dtype=np.float64), np.asarray(b.q, dtype=np.float64)
    if np.dot(qa, qb) < 0:
        qb = -qb
    angle = math.acos(min(1.0, float(np.dot(qa, qb))))
    if angle < 1e-6:
        q = qb
    else:
        q = (math.sin((1 - alpha) * angle) * qa + math.sin(alpha * angle) * qb) / math.sin(angle)
    return sapien.Pose(p=(1 - alpha) * a.p + alpha * b.p, q=q / np.linalg.norm(q))
