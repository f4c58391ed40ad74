"""Expert for Beat the Buzz: grasp the lying wand's handle near its free end with the approach
leaning toward the loop, so that the loop hangs across the gripper; meet the rotating wire
beyond its free tip with the loop's axis on the wire's, and steer the loop in along the wire to
the post while tracking the turntable."""

from __future__ import annotations

import math

import numpy as np
import sapien

from physmani_ms.experts.base import CLOSED, Expert, Meeting, PlanningFailed, down_pose, yaw_of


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
    grasp_tilt = 0.8  # rad of the approach from vertical, leaning from the handle's end toward the loop
    grasp_height = 0.016  # m of the TCP above the table at the grasp
    pregrasp = 0.06  # m back along the approach
    lift = 0.33  # m straight up after the grasp: the wand clear above the post (0.22 m) and wire
    entry = 0.3  # m along the wire of the loop's centre on arrival: clear beyond the tip (0.24 m)
    end = 0.04  # m along the wire where the traverse ends: inside the end zone (0.06 m)
    hover = 0.08  # m above the entry pose on arrival
    lower_time = 0.4  # s from hover down to the entry, at the normal speeds
    traverse_time = 1.2  # s from the entry to the end, likewise; shorter above 0.6 rad/s
    max_wait = 8.0  # s: the wire may have to turn half round toward the robot
    grip_steps = 6
    # (normal sign, pitch, roll) of the loop on the wire to try, in order: which is reachable
    # depends on the wire's heading.
    carries = ((-1.0, 0.4, 0.6), (-1.0, 0.4, -0.6), (-1.0, 0.3, 0.0), (1.0, 0.4, 0.6), (1.0, 0.4, -0.6))

    def solve(self):
        task = self.task
        wire = task.wire.pose.sp * sapien.Pose(p=[-task.wire_mid, 0.0, 0.0])
        frame = self.wire_frame = self.on_carrier(wire)
        self.grasp_wand()
        held = task.wand.pose.sp.inv() * self.tcp_pose()  # the TCP in the wand's frame
        loop = 2 * (task.loop_radius + task.loop_tube)
        self.arm.carry_box([loop, loop, 2 * task.loop_tube], held.inv())
        quicken = max(1.0, abs(self.turn_rate()) / 0.6)
        lower_time, traverse_time = self.lower_time / quicken, self.traverse_time / quicken

        def tcp_at(along, carry):
            return lambda t: frame(t) * loop_on_wire(along, *carry) * held

        def threading(carry, start):
            def at(t):
                s = min(1.0, max(0.0, (t - start) / traverse_time))
                along = self.entry + (self.end - self.entry) * (3 * s ** 2 - 2 * s ** 3)
                return tcp_at(along, carry)(t)
            return at

        meetings = tuple(Meeting(tcp_at(self.entry, carry),
                                 follow_up=lambda arrival, carry=carry: threading(carry, arrival + lower_time))
                         for carry in self.carries)
        carry = self.carries[self.intercept(meetings, self.hover, then=lower_time + traverse_time)]
        self.descend_onto(tcp_at(self.entry, carry), self.hover, lower_time)
        self.track(threading(carry, self.now), int(round(traverse_time / self.dt)) + 2)
        self.record_keypose()

    def grasp_wand(self) -> None:
        """Pre-grasp, grasp and lift, planned first and started once the sweeping wire will
        keep off the arm throughout."""
        wand = self.task.wand.pose.sp
        point = (wand * sapien.Pose(p=[self.grasp_at, 0.0, 0.0])).p
        point[2] = self.grasp_height
        grasp = down_pose(point, yaw_of(wand) + math.pi, self.grasp_tilt)
        approach = grasp.to_transformation_matrix()[:3, 2]
        reach = self.plan_rrt(sapien.Pose(p=grasp.p - self.pregrasp * approach, q=grasp.q))
        close_in = self.arm.plan_screw(grasp, reach.positions[-1])
        if close_in is None:
            raise PlanningFailed(f"no straight move onto the wand's handle at {np.round(grasp.p, 3).tolist()}")
        lift = sapien.Pose(p=grasp.p + [0.0, 0.0, self.lift], q=grasp.q)
        raise_up = self.arm.plan_screw(lift, close_in.positions[-1]) or self.arm.plan_rrt(lift, close_in.positions[-1])
        if raise_up is None:
            raise PlanningFailed(f"no move lifting the wand to {np.round(lift.p, 3).tolist()}")
        closing = np.repeat(close_in.positions[-1:], self.grip_steps, axis=0)
        self.wait_until_clear(np.concatenate([reach.positions, close_in.positions, closing, raise_up.positions]))
        for path in (reach, close_in):
            self.follow(path)
            self.record_keypose()
        self.grip(CLOSED, self.grip_steps)
        self.follow(raise_up)
        self.record_keypose()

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
