"""Expert for Beat the Buzz: grasp the lying wand's handle near its free end with the approach
leaning toward the loop, so that the loop hangs across the gripper; meet the rotating wire
beyond its free tip with the loop's axis on the wire's, and steer the loop in along the wire to
the post while tracking the turntable."""

from __future__ import annotations

import math

import numpy as np
import sapien

from physmani_ms.experts.base import FIXTURE_POINT_RADIUS, CLOSED, Expert, Meeting, PlanningFailed, down_pose, yaw_of
from physmani_ms.experts.planning import JointPath


def _turn(axis, angle: float) -> sapien.Pose:
    """Rotation by ``angle`` (rad) about the unit ``axis`` [3] of the frame it multiplies."""
    return sapien.Pose(q=[math.cos(angle / 2), *(np.asarray(axis, dtype=np.float64) * math.sin(angle / 2))])


def loop_on_wire(along: float, sign: float, pitch: float, roll: float) -> sapien.Pose:
    """The wand's pose in the wire's frame (origin on the turntable axis at wire height, x out
    along the wire, z up) with the loop centred on the wire's axis ``along`` metres out.

    At ``pitch = roll = 0`` the handle points straight up from the loop (wand x = z) and the
    loop's normal (wand z) is ``sign`` times the wire's direction. ``roll`` turns the wand about
    the wire (the loop stays threaded) and ``pitch`` tilts the loop's normal off the wire about
    the wand's y axis (the task needs |cos| > 0.7, so |pitch| < 0.79 rad)."""
    x, z = np.array([0.0, 0.0, 1.0]), np.array([sign, 0.0, 0.0])
    matrix = np.eye(4)
    matrix[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    matrix[:3, 3] = [along, 0.0, 0.0]
    return _turn([1.0, 0.0, 0.0], roll) * sapien.Pose(matrix) * _turn([0.0, 1.0, 0.0], pitch)


class BeatBuzzExpert(Expert):
    env_names = ("BeatBuzz",)
    grasp_at = 0.09  # m along the wand's x (the handle spans 0.028-0.108): near its free end
    grasp_tilts = (0.8, 0.5)  # rad of the approach from vertical, leaning from the handle's end toward the loop
    grasp_height = 0.016  # m of the TCP above the table at the grasp
    pregrasp = 0.06  # m back along the approach
    lift = 0.25  # m straight up after the grasp: the wand clear above the post (0.22 m) and wire
    entry = 0.3  # m along the wire of the loop's centre on arrival: clear beyond the tip (0.24 m)
    end = 0.04  # m along the wire where the traverse ends: inside the end zone (0.06 m)
    hover = 0.08  # m above the entry pose on arrival
    lower_time = 0.3  # s from hover down to the entry, at the normal speeds; shorter above 0.6 rad/s
    traverse_time = 1.0  # s from the entry to the end: faster, and the joint PD's lag throws the loop off the axis
    max_wait = 8.0  # s: the wire may have to turn half round toward the robot
    grip_steps = 6
    settle_time = 0.2  # s tracking the entry pose before the traverse: the loop centres on the wire
    centring_gain = 0.3  # of the loop's measured offset from the wire's axis, added up each step
    # (normal sign, pitch, roll) of the loop on the wire to try, in order: which is reachable
    # depends on the wire's heading.
    carries = ((-1.0, 0.4, 0.6), (-1.0, 0.4, -0.6), (-1.0, 0.3, 0.0), (1.0, 0.4, 0.6), (1.0, 0.4, -0.6),
               (-1.0, 0.5, 1.0), (-1.0, 0.5, -1.0), (1.0, 0.3, 0.0))

    def __init__(self, env):
        super().__init__(env)
        task = self.task
        self.held: sapien.Pose | None = None  # the TCP in the wand's frame, once grasped
        # The wire's frame (origin on the turntable's axis at wire height, x out along the wire).
        self.wire_frame = self.on_carrier(task.wire.pose.sp * sapien.Pose(p=[-task.wire_mid, 0.0, 0.0]))

    def solve(self):
        task = self.task
        self.grasp_wand()
        self.held = task.wand.pose.sp.inv() * self.tcp_pose()
        lower_time = self.lower_time / max(1.0, abs(self.turn_rate()) / 0.6)
        then = lower_time + self.settle_time + self.traverse_time
        meetings = tuple(
            Meeting(self.tcp_for(carry, self.threading(math.inf)),
                    follow_up=lambda arrival, carry=carry: self.tcp_for(
                        carry, self.threading(arrival + lower_time + self.settle_time)))
            for carry in self.carries)
        carry = self.carries[self.intercept(meetings, self.hover, then=then)]
        self.descend_onto(self.tcp_for(carry, self.threading(math.inf)), self.hover, lower_time)
        self.held = task.wand.pose.sp.inv() * self.tcp_pose()  # as held now: it may have turned in hand
        self.steer(carry, self.threading(self.now + self.settle_time),
                   int(round((self.settle_time + self.traverse_time) / self.dt)) + 2)
        self.record_keypose()

    def threading(self, start: float):
        """How far along the wire the loop's centre is at sim time ``t``: at the entry until
        ``start``, then in to the end over :attr:`traverse_time` (smooth-step)."""
        def along(t: float) -> float:
            s = min(1.0, max(0.0, (t - start) / self.traverse_time))
            return self.entry + (self.end - self.entry) * (3 * s ** 2 - 2 * s ** 3)
        return along

    def tcp_for(self, carry, along_at, correction: np.ndarray | None = None):
        """The moving TCP pose that puts the held loop on the wire, its centre ``along_at(t)``
        out at sim time ``t`` (``carry``: see :func:`loop_on_wire`), shifted by ``correction``
        [3] m in the wire's frame (read at each call)."""
        shift = np.zeros(3) if correction is None else correction
        return lambda t: self.wire_frame(t) * sapien.Pose(p=shift) * loop_on_wire(along_at(t), *carry) * self.held

    def steer(self, carry, along_at, steps: int) -> None:
        """Track :meth:`tcp_for` for ``steps`` steps, with an integral correction of the loop's
        measured offset from the wire's axis (the joint PD's lag on a turning target, slip)."""
        correction = np.zeros(3)  # wire frame
        pose_at = self.tcp_for(carry, along_at, correction)

        def at(t: float) -> sapien.Pose:
            offset = self.task.loop_in_wire_frame()[0][0].cpu().numpy().astype(np.float64)
            offset[0] = 0.0  # along the wire is the traverse, not an error
            correction[:] -= self.centring_gain * offset
            return pose_at(t)

        self.track(at, steps, ramp=1)

    def grasp_wand(self) -> None:
        """Grasp the handle and lift the wand, keeping the arm off the sweeping wire: straight
        to the pre-grasp if the whole sequence is clear now; else to above the handle first,
        there to wait for the wire to pass, with the grasp tilt (of :attr:`grasp_tilts`) whose
        moves at the wand the wire clears first. Every part is planned before it starts."""
        wand = self.task.wand.pose.sp
        point = (wand * sapien.Pose(p=[self.grasp_at, 0.0, 0.0])).p
        point[2] = self.grasp_height
        # Tilted toward the TCP's -x, which is toward the loop at the wand's own yaw: the wrist
        # stays near its start, and the pinch is the same as at yaw + pi tilted the other way.
        grasps = [down_pose(point, yaw_of(wand), -tilt) for tilt in self.grasp_tilts]
        for grasp in grasps:
            moves = self._grasp_moves(grasp, via_above=False)
            if moves is not None and self.clear_of_fixture(self._rows(moves), self.now):
                return self._execute(moves)
        best = None
        for grasp in grasps:
            moves = self._grasp_moves(grasp, via_above=True)
            if moves is not None:
                wait = self.clear_delay(self._rows(moves[1:]), self.now + moves[0].num_steps * self.dt)
                if wait is not None and (best is None or wait < best[0]):
                    best = (wait, moves)
        if best is None:
            raise PlanningFailed(f"no grasp of the handle at {np.round(point, 3).tolist()} that the wire keeps clear of")
        moves = best[1]
        self.wait_until_clear(moves[0].positions)
        self._execute(moves[:1])
        self.wait_until_clear(self._rows(moves[1:]))
        self._execute(moves[1:])

    def _grasp_moves(self, grasp: sapien.Pose, via_above: bool) -> list[JointPath] | None:
        """RRT-Connect to the pre-grasp (``via_above``: to above the grasp, then a screw move to
        the pre-grasp), then screw moves to the grasp and up to above it; ``None`` if any is
        unreachable."""
        approach = grasp.to_transformation_matrix()[:3, 2]
        above = sapien.Pose(p=grasp.p + [0.0, 0.0, self.lift], q=grasp.q)
        pregrasp = sapien.Pose(p=grasp.p - self.pregrasp * approach, q=grasp.q)
        reach = self.arm.plan_rrt(above if via_above else pregrasp, self.qpos())
        if reach is None:
            return None
        moves = [reach]
        for pose in ([pregrasp] if via_above else []) + [grasp, above]:
            path = self.arm.plan_screw(pose, moves[-1].positions[-1])
            if path is None:
                return None
            moves.append(path)
        return moves

    def _rows(self, moves: list[JointPath]) -> np.ndarray:
        """The joint targets of ``moves`` (their last two: onto the handle, then up) with the
        gripper's closing steps between those two."""
        closing = np.repeat(moves[-2].positions[-1:], self.grip_steps, axis=0)
        return np.concatenate([m.positions for m in moves[:-1]] + [closing, moves[-1].positions])

    def _execute(self, moves: list[JointPath]) -> None:
        """Follow ``moves``, a keypose after each, closing the gripper before the last one
        (the lift) if it follows the move onto the handle."""
        for i, path in enumerate(moves):
            if i == len(moves) - 1 and len(moves) > 1:
                self.grip(CLOSED, self.grip_steps)
            self.follow(path)
            self.record_keypose()

    def held_clear_of(self, tcp: sapien.Pose, points: np.ndarray) -> bool:
        """Once the wand is held: do its loop (a torus) and its handle (a segment) keep
        ``FIXTURE_POINT_RADIUS`` off each of ``points``, with the TCP at ``tcp``?"""
        if self.held is None:
            return True
        task = self.task
        wand = (tcp * self.held.inv()).to_transformation_matrix()
        local = (points - wand[:3, 3]) @ wand[:3, :3]  # the points in the wand's frame
        to_ring = np.hypot(np.hypot(local[:, 0], local[:, 1]) - task.loop_radius, local[:, 2])
        handle_start = task.loop_radius
        along = np.clip(local[:, 0], handle_start, handle_start + 2 * task.handle_half[0])
        to_handle = np.linalg.norm(local - np.stack([along, 0 * along, 0 * along], axis=1), axis=1)
        return (to_ring.min() > task.loop_tube + FIXTURE_POINT_RADIUS
                and to_handle.min() > task.handle_half[1] + FIXTURE_POINT_RADIUS)

    def fixture_points(self, t: float) -> np.ndarray:
        """The wire (every 15 mm from the post to the tip, at sim time ``t``), the post and the
        turntable's hub."""
        task = self.task
        frame = self.wire_frame(t).to_transformation_matrix()
        wire = [frame[:3, 3] + s * frame[:3, 0] for s in np.arange(task.post_radius, task.wire_length + 0.01, 0.015)]
        axis = frame[:3, 3] * np.array([1.0, 1.0, 0.0])
        post = [axis + [0.0, 0.0, z] for z in np.arange(0.01, task.wire_height + 0.05, 0.02)]
        hub = [axis + [0.04 * math.cos(a), 0.04 * math.sin(a), 0.01] for a in np.arange(0.0, 2 * math.pi, math.pi / 4)]
        return np.array(wire + post + hub)
