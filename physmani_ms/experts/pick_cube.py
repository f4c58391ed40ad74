"""Expert for Pick Cube: intercept the sled, match its motion, grasp the red cube, lift it."""

from __future__ import annotations

from physmani_ms.experts.base import CLOSED, Expert, Meeting, down_pose, lifted, square_grasp_yaw, yaw_of


class PickCubeExpert(Expert):
    env_names = ("PickCube",)
    hover = 0.08  # m above the grasp pose to arrive at
    descend_time = 0.6  # s from hover to grasp, tracking the sled
    lift = 0.2  # m

    def solve(self):
        cube = self.task.cube.pose.sp
        grasp = self.on_carrier(down_pose(cube.p, square_grasp_yaw(yaw_of(cube))))
        self.intercept(Meeting(grasp), self.hover, then=self.descend_time + 0.5)
        self.descend_onto(grasp, self.hover, self.descend_time)
        self.grip(CLOSED, pose_at=grasp)
        self.move_screw(lifted(self.tcp_pose(), self.lift))
