"""Expert for Pick Cube: intercept the sled, match its motion, grasp the red cube, lift it."""

from __future__ import annotations

import math

import numpy as np
import sapien

from physmani_ms.experts.base import Meeting, CLOSED, Expert, down_pose, lifted


def yaw_of(pose: sapien.Pose) -> float:
    """Yaw (rad) of a pose whose z axis is (about) world-vertical."""
    w, _, _, z = pose.q
    return 2 * math.atan2(z, w)


def square_grasp_yaw(object_yaw: float) -> float:
    """The gripper yaw, among those closing on faces of a square cross-section of yaw
    ``object_yaw``, nearest the robot's neutral yaw 0 (in [-pi/4, pi/4])."""
    return (object_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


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
