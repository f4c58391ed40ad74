"""Expert for Place Cup: pinch the standing cup's rim opposite its handle, meet the rotating red
branch beyond its tip with the handle's hole on the branch's axis, slide the handle in over the
knob to the hanging point while tracking the rack, and let go."""

from __future__ import annotations

import numpy as np
import sapien

from physmani_ms.experts.base import CLOSED, OPEN, Expert, Meeting, closing_along, lifted
from physmani_ms.experts.remove_cup import GRASP_BELOW_RIM, RIM_RADIUS
from physmani_ms.tasks.cup_rack import BRANCH_LENGTH, CUP_HEIGHT, HANDLE_CENTER, HANDLE_TUBE, KNOB_RADIUS


def cup_on_branch(along: float, flip: bool) -> sapien.Pose:
    """The upright cup's pose in a branch's frame (x out along the branch, z up) with its handle's
    hole centred on the branch's axis ``along`` metres out from the hanging point, the cup's y
    along the branch (``flip``: against it)."""
    y = np.array([-1.0 if flip else 1.0, 0.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    rotation = np.stack([np.cross(y, z), y, z], axis=1)
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = np.array([along, 0.0, 0.0]) - rotation @ HANDLE_CENTER
    return sapien.Pose(matrix)


class PlaceCupExpert(Expert):
    env_names = ("PlaceCup",)
    pregrasp = 0.08
    lift = 0.3  # m the cup's bottom is lifted to after the grasp: above the rack (0.25 m)
    hover = 0.1  # m above the threading start: the cup arrives clear above the branches
    lower_time = 0.6  # s
    slide_time = 0.8  # s at the normal speeds, shorter in proportion above 0.6 rad/s
    max_wait = 8.0  # s: the branch may have to turn half round toward the robot

    @property
    def start_along(self) -> float:
        """Where threading starts: the hole just clear of the knob at the branch's tip."""
        tip = BRANCH_LENGTH - self.task.hang_distance
        return tip + KNOB_RADIUS + HANDLE_TUBE + 0.015

    def solve(self):
        task = self.task
        cup = task.cup.pose.sp
        frame = cup.to_transformation_matrix()
        rim = cup.p + frame[:3, :3] @ np.array([-RIM_RADIUS, 0.0, CUP_HEIGHT - GRASP_BELOW_RIM])
        grasp = closing_along(rim, frame[:3, 0])
        self.move_rrt(lifted(grasp, self.pregrasp))
        self.move_screw(grasp)
        self.grip(CLOSED)
        self.move_screw(lifted(grasp, self.lift))

        branch = self.on_carrier(task.target_branch.pose.sp)
        rate = abs(self.turn_rate())
        slide_time = self.slide_time / max(1.0, rate / 0.6)
        holding = self.tcp_pose().inv() * task.cup.pose.sp

        def tcp_for(along: float, flip: bool, correction=np.zeros(3)):
            return lambda t: branch(t) * cup_on_branch(along, flip) * sapien.Pose(p=correction) * holding.inv()

        # The cup may hang either way round on the branch: whichever is reachable first.
        flip = bool(self.intercept(
            tuple(Meeting(tcp_for(self.start_along, flip), also=(tcp_for(0.0, flip),)) for flip in (False, True)),
            self.hover, then=self.lower_time + slide_time + 0.3))
        start = tcp_for(self.start_along, flip)
        self.descend_onto(start, self.hover, self.lower_time)
        # Put the hole, as it is held now, on the branch's axis, then slide it in.
        hole = (task.target_branch.pose.sp.inv() * sapien.Pose(p=task.handle_center()[0].cpu().numpy())).p
        correction = (cup_on_branch(self.start_along, flip).inv() * sapien.Pose(p=[self.start_along, 0.0, 0.0])).p - \
            (cup_on_branch(self.start_along, flip).inv() * sapien.Pose(p=hole)).p
        t0 = self.now

        def sliding(t: float) -> sapien.Pose:
            s = min(1.0, (t - t0) / slide_time)
            return tcp_for(self.start_along * (1 - s), flip, correction * min(1.0, 4 * s))(t)

        self.track(sliding, int(round(slide_time / self.dt)) + 3)
        self.record_keypose()
        hung = tcp_for(0.0, flip, correction)
        self.grip(OPEN, pose_at=hung)
        self.track(lambda t: lifted(hung(t), 0.05), 6, ramp=6)
