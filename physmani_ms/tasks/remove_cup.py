from typing import Any

import torch

from physmani_ms.tasks.base import register_speed_variants
from physmani_ms.tasks.cup_rack import CUP_HEIGHT, CupRackEnv


@register_speed_variants("RemoveCup", max_episode_steps=250)
class RemoveCupEnv(CupRackEnv):
    """**Task Description:**
    Grasp the cup hanging by its loop handle on the red branch of a mug tree that rotates on a
    turntable, take it off, and place it upright on the table, off the turntable.

    **Randomizations:**
    - the rack's axis is uniform in x in [0.1, 0.15] m, y in [-0.05, 0.05] m
    - angular speed uniform in [0.3, 0.6] rad/s times ``speed_scale`` (1 for normal, 2.5 for
      High: [0.75, 1.5] rad/s); direction clockwise or counter-clockwise with probability 1/2;
      start angle uniform
    - the cup starts hanging, at rest relative to the rack, 0.06 m out along the red branch

    **Success Conditions:**
    - the cup stands upright (its axis within ~18 deg of vertical) with its bottom on the table,
      clear of the turntable (its centre more than ``turntable_radius`` + 0.04 m from the rack's
      axis), and the robot is not grasping it
    """

    upright_cos = 0.95
    max_dense_reward = 4.0

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.source_branch = self.branches[0]
        self.moving_target = self.source_branch

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            yaw, rate = self.motion.state(torch.zeros(self.num_envs))
            yaw, rate = yaw[env_idx, 0], rate[env_idx, 0]
            center = self.fixture_center[env_idx]
            pose = self.hanging_pose(yaw, center)  # branch 0 points along the turntable's yaw
            self.cup.set_pose(pose)
            # Move with the rack from the first instant: rigid rotation about its axis.
            spin = torch.zeros((b, 3))
            spin[:, 2] = rate
            self.cup.set_angular_velocity(spin)
            self.cup.set_linear_velocity(torch.linalg.cross(spin, pose.p - center))

    def evaluate(self):
        cup = self.cup.pose
        axis_up = cup.to_transformation_matrix()[:, 2, 2]
        upright = axis_up > self.upright_cos
        on_table = cup.p[:, 2] < 0.01
        clear = torch.linalg.norm(cup.p[:, :2] - self.fixture_center[:, :2], dim=-1) > self.turntable_radius + 0.04
        is_grasped = self.agent.is_grasping(self.cup)
        success = upright & on_table & clear & ~is_grasped
        return dict(success=success, is_grasped=is_grasped, cup_upright=upright,
                    cup_hung=self.cup_hangs_on(self.source_branch))

    def _get_task_state_obs(self, info: dict):
        return dict(is_grasped=info["is_grasped"], cup_pose=self.cup.pose.raw_pose)

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        grip_point = self.cup.pose.p + torch.tensor([0.0, 0.0, CUP_HEIGHT / 2], device=self.device)
        center = self.fixture_center
        away = center.clone()
        away[:, 0] -= self.turntable_radius + 0.12  # a spot on the robot's side of the rack
        away[:, 2] = CUP_HEIGHT / 2 + 0.02
        return self._pick_and_deliver_reward(grip_point, away, info)
