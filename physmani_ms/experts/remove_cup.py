"""Expert for Remove Cup: grasp the hanging cup's rim from above while tracking the rotating
rack, slide the handle off the red branch over its knob, and stand the cup upright on the
table clear of the turntable."""

from __future__ import annotations

import numpy as np
import sapien

from physmani_ms.experts.base import CLOSED, OPEN, Expert, Meeting, PlanningFailed, closing_along, lifted, yaw_quat
from physmani_ms.tasks.cup_rack import CUP_HEIGHT, CUP_INNER_RADIUS, CUP_WALL

RIM_RADIUS = CUP_INNER_RADIUS + CUP_WALL / 2  # the wall's mid-line
GRASP_BELOW_RIM = 0.008  # m


def rim_grasp(cup: sapien.Pose, axis: np.ndarray) -> sapien.Pose:
    """A vertical top-down TCP pose that straddles the wall of a cup hanging on a branch: at the
    rim point on the cup's y axis (the branch's direction, level, since a hanging cup tilts about
    it) farther from the rack ``axis``, with the fingers closing along that axis. There the wall
    is a vertical strip, whatever the tilt."""
    frame = cup.to_transformation_matrix()
    y_axis = frame[:3, 1]
    rim = [cup.p + frame[:3, :3] @ np.array([0.0, side * RIM_RADIUS, CUP_HEIGHT]) for side in (1.0, -1.0)]
    rim = max(rim, key=lambda p: np.linalg.norm((p - axis)[:2]))
    return closing_along(rim - np.array([0.0, 0.0, GRASP_BELOW_RIM]), y_axis)


class RemoveCupExpert(Expert):
    env_names = ("RemoveCup",)
    hover = 0.08  # m above the rim grasp
    close_in_time = 0.6  # s, at the normal speeds; shorter in proportion above 0.6 rad/s
    slide = 0.075  # m the handle moves out along the branch: past its tip and knob
    slide_time = 0.8  # s, likewise
    place_distance = 0.23  # m from the rack's axis to where the cup is stood
    place_angles = (np.pi, 0.75 * np.pi, 1.25 * np.pi)  # rad about the axis: toward the robot first
    place_clearance = 0.004  # m of the cup's bottom above the table at release
    place_hover = 0.06  # m above the place pose, reached by RRT-Connect
    max_wait = 7.0  # s: the cup hangs tilted, so only some headings of the branch are reachable

    def solve(self):
        task = self.task
        axis = task.fixture_center[0].cpu().numpy()
        rim = self.wrist_room(rim_grasp(task.cup.pose.sp, axis))
        grasp = self.on_carrier(rim)
        outward_now = task.source_branch.pose.sp.to_transformation_matrix()[:3, 0]
        slid = self.on_carrier(sapien.Pose(p=rim.p + self.slide * outward_now, q=rim.q))
        # The reachable part of the cup's circle is short: at High speed get in and out faster.
        rate = abs(self.turn_rate())
        quicken = max(1.0, rate / 0.6)
        close_in, slide_time = self.close_in_time / quicken, self.slide_time / quicken
        self.intercept(Meeting(grasp, also=(slid,)), self.hover, then=close_in + 0.3 + slide_time)
        self.descend_onto(grasp, self.hover, close_in)
        self.grip(CLOSED, pose_at=grasp)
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
            spot = axis + np.array([self.place_distance * np.cos(angle), self.place_distance * np.sin(angle),
                                    self.place_clearance])
            if self.place_upright(spot, self.place_hover, rrt=True):
                break
        else:
            raise PlanningFailed("no reachable upright pose beside the rack")
        if not self.place_upright(spot, 0.0, rrt=False):
            raise PlanningFailed(f"no straight move down onto {np.round(spot, 3).tolist()}")
        self.grip(OPEN)
        self.move_screw(lifted(self.tcp_pose(), 0.1))

    def wrist_room(self, pose: sapien.Pose) -> sapien.Pose:
        """``pose`` or ``pose`` turned by pi about the TCP axis (the same pinch), whichever
        leaves the wrist joint more room for the rack's turning while the grasp tracks it."""
        rate = self.turn_rate()
        low, high = self.arm.planner.joint_limits[6]
        best, room = pose, -np.inf
        for candidate in (pose, pose * sapien.Pose(q=[0.0, 0.0, 0.0, 1.0])):
            qpos = self.arm.ik(candidate, self.qpos())
            if qpos is not None:
                # The wrist turns against the TCP's yaw: q7 falls while the rack turns anticlockwise.
                candidate_room = qpos[6] - low if rate > 0 else high - qpos[6]
                if candidate_room > room:
                    best, room = candidate, candidate_room
        return best

    def place_upright(self, spot: np.ndarray, height: float, rrt: bool) -> bool:
        """Move the held cup upright to ``height`` above ``spot`` (by RRT-Connect, or a screw
        move where one reaches), trying cup yaws from its current heading in 45 deg steps; False if none is
        reachable."""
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
                self.follow(path)
                self.record_keypose()
                return True
        return False
