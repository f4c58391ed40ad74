from typing import Any

import sapien
import torch
from mani_skill.utils.structs.pose import Pose

from physmani_ms.tasks.base import RotatingPhysManiEnv, register_speed_variants, uniform_xyz
from physmani_ms.tasks.shapes import add_ring, add_z_cylinder

TURNTABLE_GREY = [0.3, 0.3, 0.33, 1.0]


@register_speed_variants("InsertPeg", max_episode_steps=200)
class InsertPegEnv(RotatingPhysManiEnv):
    """**Task Description:**
    Pick up the ring lying on the table, then align it with and insert it onto the vertical peg
    mounted off-centre on a rotating base. The ring (16 capsules, clear radius ~0.023 m) slides
    over the peg (radius 0.012 m, 0.1 m tall) and, once on it, is carried round by contact.

    **Randomizations:**
    - the base's centre is uniform in x in [0.08, 0.14] m, y in [-0.05, 0.05] m
    - angular speed uniform in [0.4, 0.8] rad/s times ``speed_scale`` (1 for normal, 2.5 for
      High: [1.0, 2.0] rad/s; the peg, 0.08 m off the axis, moves at 0.03-0.16 m/s)
    - direction clockwise or counter-clockwise with probability 1/2, start angle uniform
    - the ring's xy position is uniform in x in [-0.26, -0.18] m, y in [-0.15, 0.15] m, lying flat

    **Success Conditions:**
    - the ring's centre is within ``insert_tolerance`` (0.014 m) of the peg's axis and at least
      ``insert_depth`` (0.02 m) below the peg's tip
    """

    speed_range = (0.4, 0.8)
    fixture_center_range = ((0.08, 0.14), (-0.05, 0.05))
    base_radius = 0.13
    base_half_height = 0.01
    peg_offset = 0.08
    peg_radius = 0.012
    peg_height = 0.1
    ring_radius = 0.03  # centre line
    ring_tube = 0.007
    insert_tolerance = 0.014
    insert_depth = 0.02
    ring_region = ((-0.26, -0.18), (-0.15, 0.15))
    moving_target_spin_axis = (0.0, 0.0, 1.0)  # the peg, a cylinder about its link's z
    max_dense_reward = 4.0

    def _build_fixture_carrier(self, builder, carrier):
        h = self.base_half_height
        add_z_cylinder(carrier, self.base_radius, h, [0, 0, h], color=TURNTABLE_GREY)
        peg = builder.create_link_builder(carrier)
        peg.set_name("peg")
        peg.set_joint_name("peg_mount")
        peg.set_joint_properties("fixed", limits=[], pose_in_parent=sapien.Pose(p=[self.peg_offset, 0, 2 * h]),
                                 pose_in_child=sapien.Pose())
        add_z_cylinder(peg, self.peg_radius, self.peg_height / 2, [0, 0, self.peg_height / 2],
                       color=[0.85, 0.1, 0.1, 1])

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        add_ring(builder, [0, 0, 0], self.ring_radius, self.ring_tube, color=[0.1, 0.35, 0.9, 1])
        builder.initial_pose = sapien.Pose(p=[-0.2, 0, self.ring_tube])
        self.ring = builder.build(name="ring")
        self.peg = self.fixture.links_map["peg"]
        self.moving_target = self.peg

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            self.ring.set_pose(Pose.create_from_pq(uniform_xyz(b, self.ring_region, self.ring_tube + 1e-3)))

    def peg_tip(self) -> torch.Tensor:
        """[B, 3] world position of the centre of the peg's top."""
        return self.peg.pose.p + torch.tensor([0.0, 0.0, self.peg_height], device=self.device)

    def evaluate(self):
        local = self.ring.pose.p - self.peg.pose.p  # the peg stands upright: its frame is z-up
        off_axis = torch.linalg.norm(local[:, :2], dim=-1)
        inserted = (off_axis < self.insert_tolerance) & (local[:, 2] < self.peg_height - self.insert_depth)
        is_grasped = self.agent.is_grasping(self.ring)
        return dict(success=inserted, is_grasped=is_grasped, ring_off_axis=off_axis)

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            ring_pose=self.ring.pose.raw_pose,
            ring_to_peg_tip_pos=self.peg_tip() - self.ring.pose.p,
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        above_tip = self.peg_tip() + torch.tensor([0.0, 0.0, 0.03], device=self.device)
        return self._pick_and_deliver_reward(self.ring.pose.p, above_tip, info)
