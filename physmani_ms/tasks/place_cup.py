from typing import Any

import torch
from mani_skill.utils.structs.pose import Pose

from physmani_ms.rotations import yaw_quaternions
from physmani_ms.tasks.base import register_speed_variants, uniform_xyz
from physmani_ms.tasks.cup_rack import CUP_HEIGHT, CupRackEnv


@register_speed_variants("PlaceCup", max_episode_steps=250)
class PlaceCupEnv(CupRackEnv):
    """**Task Description:**
    Pick up the cup standing on the table and hang it by its loop handle on the red branch of a
    mug tree that rotates on a turntable (3 horizontal branches at 0.22 m, 120 deg apart).

    **Randomizations:**
    - the rack's axis is uniform in x in [0.1, 0.15] m, y in [-0.05, 0.05] m
    - angular speed uniform in [0.3, 0.6] rad/s times ``speed_scale`` (1 for normal, 2.5 for
      High: [0.75, 1.5] rad/s); direction clockwise or counter-clockwise with probability 1/2;
      start angle uniform
    - the cup stands upright at x uniform in [-0.26, -0.18] m, y in [-0.12, 0.12] m, with its
      handle at a yaw uniform in [-pi/2, pi/2] (pointing away from the robot's side, +-90 deg)

    **Success Conditions:**
    - the red branch passes through the cup's handle hole, the cup hangs off the table, and the
      robot is not grasping it
    """

    cup_region = ((-0.26, -0.18), (-0.12, 0.12))
    max_dense_reward = 4.0

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.target_branch = self.branches[0]
        self.moving_target = self.target_branch

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            xyz = uniform_xyz(b, self.cup_region, 0.0)
            yaw = torch.empty(b).uniform_(-torch.pi / 2, torch.pi / 2)
            self.cup.set_pose(Pose.create_from_pq(xyz, yaw_quaternions(yaw)))

    def evaluate(self):
        hung = self.cup_hangs_on(self.target_branch)
        is_grasped = self.agent.is_grasping(self.cup)
        return dict(success=hung & ~is_grasped, cup_hung=hung, is_grasped=is_grasped)

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            cup_pose=self.cup.pose.raw_pose,
            handle_to_branch_pos=self.target_branch.pose.p - self.handle_center(),
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        grip_point = self.cup.pose.p + torch.tensor([0.0, 0.0, CUP_HEIGHT / 2], device=self.device)
        return self._pick_and_deliver_reward(self.handle_center(), self.target_branch.pose.p, info,
                                             grasp_p=grip_point)
