from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.utils.randomization import random_quaternions
from mani_skill.utils.building import actors
from mani_skill.utils.structs.pose import Pose

from physmani_ms.tasks.base import DISTRACTOR_COLORS, PhysManiEnv, register_speed_variants
from physmani_ms.tasks.shapes import add_box

GRIP_MATERIAL = dict(static_friction=1.5, dynamic_friction=1.2, restitution=0.0)


@register_speed_variants("PickCube", max_episode_steps=200)
class PickCubeEnv(PhysManiEnv):
    """**Task Description:**
    Pick up the red cube, which rides on a sled moving across the table, from among 3 static cubes
    of other colours, and lift it. The sled carries the cube by friction only; once grasped the
    cube is a free dynamic body that follows the gripper.

    **Randomizations:**
    - the sled's motion centre is uniform in x in [0.0, 0.08] m, y in [-0.08, 0.08] m
    - motion pattern: linear back-and-forth (random heading in [0, 2pi), trapezoidal speed
      profile, 2 m/s^2 turnarounds) or circular (random start angle), each with probability 1/2;
      direction +-1 and start phase uniform over one period
    - amplitude (half-stroke or radius) in [0.08, 0.14] m; speed in [0.06, 0.12] m/s times
      ``speed_scale`` (1 for normal, 2.5 for High: [0.15, 0.30] m/s)
    - the red cube's xy offset on the sled in [-0.02, 0.02] m and its yaw in [0, 2pi)
    - the 3 distractor cubes sit on a ring of radius 0.28 m around the motion centre (outside the
      sled's reach) at a random rotation, +-0.2 rad jitter each, random yaw; colours drawn
      without replacement from 7 non-red colours

    **Success Conditions:**
    - the red cube's centre is at least ``lift_height`` (0.12 m) above the table
    - and the robot is grasping it
    """

    cube_half_size = 0.02
    num_distractors = 3
    distractor_ring_radius = 0.28
    lift_height = 0.12
    sled_half_size = (0.06, 0.06, 0.005)
    max_dense_reward = 4.0

    def _build_fixture_carrier(self, builder, carrier):
        add_box(carrier, self.sled_half_size, sapien.Pose(p=[0, 0, self.sled_half_size[2]]),
                color=[0.35, 0.35, 0.38, 1.0], physx_material=sapien.physx.PhysxMaterial(**GRIP_MATERIAL))

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        h = self.cube_half_size
        builder = self.scene.create_actor_builder()
        builder.add_box_collision(half_size=[h] * 3, material=sapien.physx.PhysxMaterial(**GRIP_MATERIAL))
        builder.add_box_visual(half_size=[h] * 3, material=sapien.render.RenderMaterial(base_color=[1, 0, 0, 1]))
        builder.initial_pose = sapien.Pose(p=[0, 0, 0.5])
        self.cube = builder.build(name="cube")
        self.moving_target = self.cube
        self.distractors = [
            self.build_recolorable(
                lambda i, k=k: actors.build_cube(
                    self.scene, half_size=h, color=[0.5, 0.5, 0.5, 1], name=f"distractor_{k}_{i}",
                    scene_idxs=[i], initial_pose=sapien.Pose(p=[0.3, 0.1 * k, h]),
                ),
                name=f"distractor_{k}",
            )
            for k in range(self.num_distractors)
        ]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            h = self.cube_half_size
            start, _ = self._carrier_offset(*self.motion.state(torch.zeros(self.num_envs)))
            xyz = self.fixture_center[env_idx] + start[env_idx]  # the sled's centre at t = 0
            xyz[:, :2] += torch.empty((b, 2)).uniform_(-0.02, 0.02)
            xyz[:, 2] = self.fixture_base_z + 2 * self.sled_half_size[2] + h
            self.cube.set_pose(Pose.create_from_pq(xyz, random_quaternions(b, lock_x=True, lock_y=True)))

            ring = torch.rand(b) * 2 * np.pi
            colors = torch.rand((b, len(DISTRACTOR_COLORS))).argsort(dim=1)
            for k, distractor in enumerate(self.distractors):
                angle = ring + 2 * np.pi * k / self.num_distractors + torch.empty(b).uniform_(-0.2, 0.2)
                p = self.fixture_center[env_idx].clone()
                p[:, 0] += self.distractor_ring_radius * torch.cos(angle)
                p[:, 1] += self.distractor_ring_radius * torch.sin(angle)
                p[:, 2] = h
                distractor.set_pose(Pose.create_from_pq(p, random_quaternions(b, lock_x=True, lock_y=True)))
                self.recolor(distractor, env_idx, DISTRACTOR_COLORS[colors[:, k].cpu()])

    def evaluate(self):
        is_grasped = self.agent.is_grasping(self.cube)
        is_lifted = self.cube.pose.p[:, 2] >= self.lift_height
        return dict(success=is_grasped & is_lifted, is_grasped=is_grasped, is_lifted=is_lifted)

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            tcp_to_obj_pos=self.cube.pose.p - self.agent.tcp_pose.p,
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        cube_p = self.cube.pose.p
        goal_p = torch.cat([cube_p[:, :2], torch.full_like(cube_p[:, 2:], self.lift_height)], dim=1)
        return self._pick_and_deliver_reward(cube_p, goal_p, info)

