from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.utils.randomization import random_quaternions
from mani_skill.utils.building import actors
from mani_skill.utils.structs.pose import Pose

from physmani_ms.tasks.base import DISTRACTOR_COLORS, PhysManiEnv, in_local_box, register_speed_variants
from physmani_ms.tasks.shapes import add_box, add_open_box

PAPER_GREY = [0.82, 0.8, 0.74, 1.0]


@register_speed_variants("DepositRubbish", max_episode_steps=200)
class DepositRubbishEnv(PhysManiEnv):
    """**Task Description:**
    Pick up the rubbish (a crumpled paper ball) from among other items on the table (a can and a
    sponge) and deposit it into an open bin that moves across the table. The bin carries whatever
    lies in it by contact.

    **Randomizations:**
    - the bin's motion centre is uniform in x in [0.12, 0.18] m, y in [-0.05, 0.05] m
    - motion pattern: linear back-and-forth (random heading in [0, 2pi), trapezoidal speed
      profile, 2 m/s^2 turnarounds) or circular (random start angle), each with probability 1/2;
      direction +-1 and start phase uniform over one period
    - amplitude (half-stroke or radius) in [0.06, 0.12] m; speed in [0.06, 0.12] m/s times
      ``speed_scale`` (1 for normal, 2.5 for High: [0.15, 0.30] m/s)
    - the rubbish, the can and the sponge take the three slots y = c + {-0.12, 0, 0.12} m in a
      random order, c uniform in [-0.05, 0.05] m, x uniform in [-0.26, -0.18] m each, with random
      yaw; the can's and the sponge's colours are drawn without replacement from 7 colours

    **Success Conditions:**
    - the rubbish's centre is inside the bin (within its inner walls, below its rim) and the robot
      is not grasping it
    """

    bin_inner_half = (0.065, 0.065)
    bin_height = 0.08
    bin_wall = 0.006
    rubbish_half = 0.018
    can_radius, can_half_height = 0.025, 0.045
    sponge_half = (0.035, 0.022, 0.015)
    slot_spacing = 0.12
    items_x_range = (-0.26, -0.18)
    amplitude_range = (0.06, 0.12)
    fixture_center_range = ((0.12, 0.18), (-0.05, 0.05))
    max_dense_reward = 4.0

    def _build_fixture_carrier(self, builder, carrier):
        add_open_box(carrier, self.bin_inner_half, self.bin_height, self.bin_wall, color=[0.15, 0.45, 0.25, 1])

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        s = self.rubbish_half
        # A crumpled ball: three boxes turned against each other, as collision and as visual.
        for rpy in ([0, 0, 0], [0.6, 0.4, 0.0], [-0.5, 0.3, 0.9]):
            pose = sapien.Pose(q=_rpy_to_quat(rpy))
            add_box(builder, [s, s * 0.85, s * 0.75], pose, color=PAPER_GREY)
        builder.initial_pose = sapien.Pose(p=[-0.2, 0, s])
        self.rubbish = builder.build(name="rubbish")
        self.can = self.build_recolorable(
            lambda i: actors.build_cylinder(
                self.scene, radius=self.can_radius, half_length=self.can_half_height,
                color=[0.5, 0.5, 0.5, 1], name=f"can_{i}", scene_idxs=[i],
                initial_pose=sapien.Pose(p=[-0.2, 0.12, self.can_radius])),
            name="can",
        )
        self.sponge = self.build_recolorable(
            lambda i: actors.build_box(
                self.scene, half_sizes=list(self.sponge_half), color=[0.5, 0.5, 0.5, 1], name=f"sponge_{i}",
                scene_idxs=[i], initial_pose=sapien.Pose(p=[-0.2, -0.12, self.sponge_half[2]])),
            name="sponge",
        )
        self.bin = self.fixture_carrier
        self.moving_target = self.bin

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            slots = torch.rand((b, 3)).argsort(dim=1).float() - 1.0  # a permutation of {-1, 0, 1}
            center_y = torch.empty(b).uniform_(-0.05, 0.05)
            # Cans lie on their side (ManiSkill cylinders run along x): rest height = radius.
            heights = (self.rubbish_half, self.can_radius, self.sponge_half[2])
            for k, (item, z) in enumerate(zip((self.rubbish, self.can, self.sponge), heights)):
                xyz = torch.zeros((b, 3))
                xyz[:, 0] = torch.empty(b).uniform_(*self.items_x_range)
                xyz[:, 1] = center_y + self.slot_spacing * slots[:, k]
                xyz[:, 2] = z
                item.set_pose(Pose.create_from_pq(xyz, random_quaternions(b, lock_x=True, lock_y=True)))
            colors = torch.rand((b, len(DISTRACTOR_COLORS))).argsort(dim=1).cpu()
            self.recolor(self.can, env_idx, DISTRACTOR_COLORS[colors[:, 0]])
            self.recolor(self.sponge, env_idx, DISTRACTOR_COLORS[colors[:, 1]])

    def bin_opening(self) -> torch.Tensor:
        """[B, 3] world position of the centre of the bin's opening."""
        return self.bin.pose.p + torch.tensor([0.0, 0.0, self.bin_height], device=self.device)

    def evaluate(self):
        ix, iy = self.bin_inner_half
        in_bin = in_local_box(self.rubbish.pose, self.bin.pose,
                              [-ix, -iy, self.bin_wall], [ix, iy, self.bin_height])
        is_grasped = self.agent.is_grasping(self.rubbish)
        return dict(success=in_bin & ~is_grasped, in_bin=in_bin, is_grasped=is_grasped)

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            rubbish_pose=self.rubbish.pose.raw_pose,
            rubbish_to_bin_pos=self.bin_opening() - self.rubbish.pose.p,
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        above_bin = self.bin_opening() + torch.tensor([0.0, 0.0, 0.06], device=self.device)
        return self._pick_and_deliver_reward(self.rubbish.pose.p, above_bin, info)


def _rpy_to_quat(rpy) -> list[float]:
    pose = sapien.Pose()
    pose.set_rpy(np.asarray(rpy, dtype=float))
    return list(pose.q)
