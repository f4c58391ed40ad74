"""Expert for Insert Peg: grasp the ring by its rim, meet the rotating peg, lower the ring over
it while tracking the peg's circular motion, let go, and rise clear."""

from __future__ import annotations

import math

import numpy as np
import sapien

from physmani_ms.experts.base import CLOSED, OPEN, Expert, Meeting, down_pose, lifted


class InsertPegExpert(Expert):
    env_names = ("InsertPeg",)
    pregrasp = 0.08  # m above the rim grasp
    grasp_height = 0.012  # m of the TCP above the table when it closes on the lying ring's tube
    carry_height = 0.18  # m the ring is lifted to after the grasp
    hover = 0.05  # m of the ring's centre above the peg's tip on arrival
    depth = 0.04  # m of the ring's centre below the peg's tip at release
    lower_time = 0.6  # s from hover to release depth, tracking the peg
    retreat = 0.08  # m the open gripper rises while tracking, before the episode settles
    finger_clearance = 0.006  # m the ring's centre sits off the peg's axis toward the fingers

    def solve(self):
        task = self.task
        ring = task.ring.pose.sp
        # The rim point nearest the robot (-x of the ring's centre), fingers closing radially.
        rim = ring.p + np.array([-task.ring_radius, 0.0, 0.0])
        rim[2] = self.grasp_height
        grasp = down_pose(rim, math.pi / 2)
        self.move_rrt(lifted(grasp, self.pregrasp))
        self.move_screw(grasp)
        self.grip(CLOSED)
        self.move_screw(lifted(grasp, self.carry_height - self.grasp_height))
        # Where the TCP must be for the ring's centre to be at a point, as the ring hangs now.
        tcp = self.tcp_pose()
        ring_from_tcp = (sapien.Pose(q=tcp.q) * (tcp.inv() * task.ring.pose.sp)).p  # world frame
        # The inner finger sits inside the ring's hole: put the peg on the hole's far side.
        toward_fingers = -ring_from_tcp * np.array([1.0, 1.0, 0.0])
        toward_fingers /= np.linalg.norm(toward_fingers)
        tip = self.on_carrier(sapien.Pose(p=task.peg_tip()[0].cpu().numpy()))

        def tcp_for_ring_at(t: float) -> sapien.Pose:
            centre = tip(t).p - np.array([0.0, 0.0, self.depth]) + self.finger_clearance * toward_fingers
            return sapien.Pose(p=centre - ring_from_tcp, q=tcp.q)

        rise = self.hover + self.depth
        self.intercept(Meeting(tcp_for_ring_at), rise, then=self.lower_time + 0.6)
        self.descend_onto(tcp_for_ring_at, rise, self.lower_time)
        self.grip(OPEN, pose_at=tcp_for_ring_at)
        self.track(lambda t: lifted(tcp_for_ring_at(t), self.retreat), int(round(0.4 / self.dt)), ramp=6)
