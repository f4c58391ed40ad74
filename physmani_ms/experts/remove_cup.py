"""Expert for Remove Cup: pinch the hanging cup's rim, coming in along its tilted axis while
tracking the rotating rack, slide the handle off the red branch over its knob, and stand the cup
upright on the table clear of the turntable."""

from __future__ import annotations

import numpy as np
import sapien

from physmani_ms.experts.base import CLOSED, OPEN, Expert, Meeting, PlanningFailed, closing_along, lifted, yaw_quat
from physmani_ms.tasks.cup_rack import CUP_HEIGHT, CUP_INNER_RADIUS, CUP_WALL

RIM_RADIUS = CUP_INNER_RADIUS + CUP_WALL / 2  # the wall's mid-line
GRASP_BELOW_RIM = 0.008  # m
GRASP_OUTSIDE_WALL = 0.005
"""m the hanging cup's grasp centre lies outside the wall's mid-line: the inner finger, open,
then clears the far side of the rim (an open Panda finger's inner face is 0.04 m from the TCP)."""


def rim_grasp(cup: sapien.Pose, axis: np.ndarray) -> sapien.Pose:
    """A vertical top-down TCP pose that straddles the wall of a cup hanging on a branch: at the
    rim point on the cup's y axis (the branch's direction, level, since a hanging cup tilts about
    it) farther from the rack ``axis``, ``GRASP_OUTSIDE_WALL`` beyond the wall's mid-line and
    ``GRASP_BELOW_RIM`` below the rim (world z), with the fingers closing along that axis. There
    the wall is a vertical strip, whatever the tilt."""
    frame = cup.to_transformation_matrix()
    y_axis = frame[:3, 1]
    rim = [cup.p + frame[:3, :3] @ np.array([0.0, side * (RIM_RADIUS + GRASP_OUTSIDE_WALL), CUP_HEIGHT]) for side in (1.0, -1.0)]
    rim = max(rim, key=lambda p: np.linalg.norm((p - axis)[:2]))
    return closing_along(rim - np.array([0.0, 0.0, GRASP_BELOW_RIM]), y_axis)


class RemoveCupExpert(Expert):
    env_names = ("RemoveCup",)
    hover = 0.08  # m out from the rim grasp along the approach (:meth:`back_off`)
    approach_lean = 0.28
    """rad the approach to the rim grasp leans from the hanging cup's axis toward its centre line:
    the fingers come in over the opening and move out onto the wall. Over seeds 0-99, straight
    along the axis (0) solved 83 normal / 97 High episodes, this lean 91 / 98."""
    close_in_time = 0.35  # s, at most; less above 1 rad/s, so the rack turns at most 0.35 rad meanwhile
    grip_steps = 6  # control steps the fingers take to close on the rim, tracking it
    slide_time = 0.45  # s, at most; likewise
    slide_past_knob = 0.075  # m the handle moves out along the branch: past its tip and knob
    sweep_clearance = 0.035
    """m further out where the rack turns anticlockwise, toward the hanging cup's body: once the
    cup stops turning with it, the branch tip sweeps round into where the body was."""
    place_distance = 0.23  # m from the rack's axis to where the cup is stood
    place_angles = (np.pi, 0.75 * np.pi, 1.25 * np.pi)  # rad about the axis: toward the robot first
    place_clearance = 0.004  # m of the cup's bottom above the table at release
    place_hover = 0.06  # m above the place pose, reached by RRT-Connect
    carry_slowdown = 1.4  # times slower than the Panda's planning limits: a rim pinch lets a fast-swung cup slip
    max_wait = 7.0  # s: the cup hangs tilted, so only some headings of the branch are reachable
    follow_slack = 0.4
    """s longer than it lasts that a meeting's grasp-and-slide must stay followable by IK: the
    tracking aims ahead (``TRACKING_LEAD``), and IK fails short of a joint's limit."""

    def __init__(self, env):
        super().__init__(env)
        task = self.task
        self.axis = task.fixture_center[0].cpu().numpy()
        # The approach to the rim grasp (:meth:`back_off`), in the rack-fixed frame there: the
        # hanging cup's axis, leant toward the cup's centre line.
        cup, grasp = task.cup.pose.sp, rim_grasp(task.cup.pose.sp, self.axis).p
        frame = cup.to_transformation_matrix()[:3, :3]
        outward = frame[:, 1] * np.sign((grasp - cup.p) @ frame[:, 1])
        direction = np.cos(self.approach_lean) * frame[:, 2] - np.sin(self.approach_lean) * outward
        self.approach = self.rack_frame(grasp).T @ direction
        self.slide = self.slide_past_knob + (self.sweep_clearance if self.turn_rate() > 0 else 0.0)

    def solve(self):
        task = self.task
        outward_now = task.source_branch.pose.sp.to_transformation_matrix()[:3, 0]
        # The reachable part of the cup's circle is short: at High speed get in and out faster.
        quicken = max(1.0, abs(self.turn_rate()))
        close_in, slide_time = self.close_in_time / quicken, self.slide_time / quicken
        meetings = tuple(self.rim_meeting(rim, outward_now, close_in, slide_time)
                         for rim in self.wrist_order(rim_grasp(task.cup.pose.sp, self.axis)))
        grasp = meetings[self.intercept(meetings, self.hover, iterations=6)].pose_at
        self.descend_onto(grasp, self.hover, close_in)
        self.grip(CLOSED, steps=self.grip_steps, pose_at=grasp)
        # Centre the handle's hole on the branch (as measured now, in hand), then slide it out
        # along the rotating branch.
        tcp, branch = self.tcp_pose(), task.source_branch.pose.sp
        rotation = branch.to_transformation_matrix()[:3, :3]
        hole = (branch.inv() * sapien.Pose(p=task.handle_center()[0].cpu().numpy())).p
        centring = rotation @ np.array([0.0, -hole[1], -hole[2]])
        outward = rotation[:, 0]
        carrier = self.on_carrier(sapien.Pose())
        start = self.now

        def sliding(t: float) -> sapien.Pose:
            s = min(1.0, (t - start) / slide_time)
            shift = centring * min(1.0, 4 * s) + outward * self.slide * s
            return carrier(t) * sapien.Pose(p=tcp.p + shift, q=tcp.q)

        self.track(sliding, int(round(slide_time / self.dt)) + 2)
        self.record_keypose()
        # Stand it upright at the spot: the TCP pose that puts the cup, as held now, upright
        # there; planned by RRT-Connect to above it, then re-aimed with the cup as held on
        # arrival (the pinch lets it turn a little in hand) for the final straight move down.
        for angle in self.place_angles:
            spot = self.axis + np.array([self.place_distance * np.cos(angle),
                                         self.place_distance * np.sin(angle), self.place_clearance])
            if self.place_upright(spot, self.place_hover, rrt=True):
                break
        else:
            raise PlanningFailed("no reachable upright pose beside the rack")
        if not self.place_upright(spot, 0.0, rrt=False):
            raise PlanningFailed(f"no straight move down onto {np.round(spot, 3).tolist()}")
        self.grip(OPEN)
        self.move_screw(lifted(self.tcp_pose(), 0.1))

    def rack_frame(self, p: np.ndarray) -> np.ndarray:
        """[3, 3] columns: the outward radial, anticlockwise tangent and up unit vectors (world)
        at ``p`` about the rack's axis; a frame that turns with the rack, for points on it."""
        radial = (p - self.axis) * np.array([1.0, 1.0, 0.0])
        radial /= np.linalg.norm(radial)
        return np.stack([radial, [-radial[1], radial[0], 0.0], [0.0, 0.0, 1.0]], axis=1)

    def back_off(self, pose: sapien.Pose, distance: float) -> sapien.Pose:
        """Backed off along ``approach`` (turning with the rack): the fingers come in through the
        cup's opening, not over its handle."""
        return sapien.Pose(p=pose.p + distance * self.rack_frame(pose.p) @ self.approach, q=pose.q)

    def rim_meeting(self, rim: sapien.Pose, outward: np.ndarray, close_in: float, slide_time: float) -> Meeting:
        """The :class:`Meeting` at the rim grasp ``rim`` (now; it turns with the rack), followed
        by what :meth:`solve` does on arrival: close in on it over ``close_in`` s, grip, then slide
        ``slide`` m out along the branch (``outward`` now) over ``slide_time`` s."""
        grasp = self.on_carrier(rim)
        slid = self.on_carrier(sapien.Pose(p=rim.p + self.slide * outward, q=rim.q))
        gripped = close_in + self.grip_steps * self.dt

        def follow_up(arrival: float):
            descending = self.closing_in(grasp, self.hover, arrival, close_in)

            def pose_at(t: float) -> sapien.Pose:
                since = t - arrival
                if since < close_in:
                    return descending(t)
                s = min(1.0, max(0.0, since - gripped) / slide_time)
                start, end = grasp(t), slid(t)
                return sapien.Pose(p=(1.0 - s) * start.p + s * end.p, q=start.q)
            return pose_at

        return Meeting(grasp, follow_up=follow_up, follow_up_time=gripped + slide_time + self.follow_slack)

    def wrist_order(self, pose: sapien.Pose) -> list[sapien.Pose]:
        """``pose`` and ``pose`` turned by pi about the TCP axis (the same pinch), the one that
        leaves the wrist joint more room for the rack's turning (from the arm's IK now) first."""
        rate = self.turn_rate()
        low, high = self.arm.planner.joint_limits[6]

        def room(candidate: sapien.Pose) -> float:
            qpos = self.arm.ik(candidate, self.qpos())
            if qpos is None:
                return -np.inf
            # The wrist turns against the TCP's yaw: q7 falls while the rack turns anticlockwise.
            return qpos[6] - low if rate > 0 else high - qpos[6]

        return sorted((pose, pose * sapien.Pose(q=[0.0, 0.0, 0.0, 1.0])), key=room, reverse=True)

    def place_upright(self, spot: np.ndarray, height: float, rrt: bool) -> bool:
        """Move the held cup upright to ``height`` above ``spot`` (by RRT-Connect, or a screw
        move where one reaches; ``carry_slowdown`` times slower than planned), trying cup yaws
        from its current heading in 45 deg steps; False if none is reachable."""
        cup = self.task.cup.pose.sp
        holding = self.tcp_pose().inv() * cup
        heading = float(np.arctan2(*cup.to_transformation_matrix()[:3, 0][[1, 0]]))
        for turn in (0.0, 0.785, -0.785, 1.571, -1.571, 2.356, -2.356, 3.142):
            yaw = heading + turn
            upright = sapien.Pose(p=spot + np.array([0.0, 0.0, height]), q=yaw_quat(yaw))
            target = upright * holding.inv()
            path = self.arm.plan_rrt(target, self.qpos()) if rrt else (
                self.arm.plan_screw(target, self.qpos()) or self.arm.plan_rrt(target, self.qpos()))
            if path is not None:
                self.follow(path.slowed(self.carry_slowdown))
                self.record_keypose()
                return True
        return False
