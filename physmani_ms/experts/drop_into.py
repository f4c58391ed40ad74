"""Experts for the drop tasks (Drop Hoop, Deposit Rubbish): pick a static object off the table,
then meet the moving container, match its motion above the opening, and let go there, so that
the object falls with the container's velocity."""

from __future__ import annotations

import numpy as np
import sapien

from physmani_ms.experts.base import (CLOSED, OPEN, Expert, Meeting, down_pose, down_yaw, lifted, square_grasp_yaw,
                                      yaw_of)


class DropIntoExpert(Expert):
    """Subclasses say what to pick (:meth:`grasp_pose`) and where the opening is (:meth:`opening`)."""

    pregrasp = 0.08  # m above the grasp pose
    carry_height = 0.15  # m the object is lifted after the grasp
    release_clearance = 0.06  # m between the opening and the TCP (the object's centre) at release
    match_time = 0.3  # s of tracking above the opening before letting go
    after_release = 0.4  # s of tracking after letting go, while the object drops clear
    release_tilt = 0.0  # rad the gripper tilts forward at release, to reach further (down_pose)

    def grasp_pose(self) -> sapien.Pose:
        raise NotImplementedError

    def opening(self) -> np.ndarray:
        raise NotImplementedError

    def solve(self):
        grasp = self.grasp_pose()
        self.move_rrt(lifted(grasp, self.pregrasp))
        self.move_screw(grasp)
        self.grip(CLOSED)
        self.move_screw(lifted(grasp, self.carry_height))
        release = self.on_carrier(down_pose(self.opening(), down_yaw(grasp), self.release_tilt))
        self.intercept(Meeting(release), self.release_clearance, then=self.match_time + self.after_release,
                       descend=False)
        above = lambda t: lifted(release(t), self.release_clearance)  # noqa: E731
        self.track(above, int(round(self.match_time / self.dt)))
        self.grip(OPEN, steps=int(round(self.after_release / self.dt)), pose_at=above)


class DropHoopExpert(DropIntoExpert):
    env_names = ("DropHoop",)
    release_clearance = 0.09
    release_tilt = 0.9  # the hoop, 0.25 m up, is out of a vertical gripper's reach beyond x ~ 0.15

    def grasp_pose(self):
        return down_pose(self.task.ball.pose.sp.p)

    def opening(self):
        return self.task.hoop_center()[0].cpu().numpy()


class DepositRubbishExpert(DropIntoExpert):
    env_names = ("DepositRubbish",)
    release_tilt = 0.5

    def grasp_pose(self):
        rubbish = self.task.rubbish.pose.sp
        return down_pose(rubbish.p, square_grasp_yaw(yaw_of(rubbish)))

    def opening(self):
        return self.task.bin_opening()[0].cpu().numpy()
