import math
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.utils.structs.pose import Pose

from physmani_ms.rotations import yaw_quaternions
from physmani_ms.tasks.base import RotatingPhysManiEnv, register_speed_variants, uniform_xyz
from physmani_ms.tasks.shapes import add_box, add_polyline, add_ring, add_z_cylinder, circle_points, segment_distance

WIRE_METAL = [0.75, 0.72, 0.3, 1.0]


@register_speed_variants("BeatBuzz", max_episode_steps=250)
class BeatBuzzEnv(RotatingPhysManiEnv):
    """**Task Description:**
    Beat the buzz on a rotating wire: grasp the wand (a loop with a handle) lying on the table,
    thread its loop onto the free tip of a horizontal wire that sweeps round on a turntable, and
    steer it along the wire to the wire's end at the post, keeping the wire inside the loop
    without ever touching it. The wire runs radially from the post (start: the free tip, 0.24 m
    out; end: within 0.06 m of the axis) at 0.2 m height.

    **Randomizations:**
    - the turntable's axis is uniform in x in [0.1, 0.15] m, y in [-0.05, 0.05] m
    - angular speed uniform in [0.25, 0.5] rad/s times ``speed_scale`` (1 for normal, 2.5 for
      High: [0.625, 1.25] rad/s; the tip moves at 0.06-0.3 m/s); direction clockwise or
      counter-clockwise with probability 1/2; start angle uniform
    - the wand lies flat at x uniform in [-0.26, -0.18] m, y in [-0.12, 0.12] m, yaw uniform in
      [-pi/4, pi/4] (handle toward +x)

    **Success Conditions:**
    - the wire has stayed inside the loop (loop centre within the clear radius of the wire's
      axis, loop plane across the wire) without interruption from the start zone (the outer
      0.04 m) to the end zone (within 0.06 m of the axis), and the loop has never touched the wire

    **Failure Conditions:**
    - any contact between the loop wand and the wire (a contact impulse in any physics substep,
      or the loop's capsules overlapping the wire's at a control step); it ends the episode
    """

    speed_range = (0.25, 0.5)
    fixture_center_range = ((0.1, 0.15), (-0.05, 0.05))
    wire_height = 0.2
    wire_length = 0.24
    wire_radius = 0.005
    post_radius = 0.012
    loop_radius = 0.028  # centre line
    loop_tube = 0.004
    loop_segments = 16
    handle_half = (0.04, 0.007, 0.007)
    start_zone = 0.04  # outermost part of the wire
    end_zone = 0.06  # from the axis
    min_alignment = 0.7  # |cos| between loop normal and wire
    wand_region = ((-0.26, -0.18), (-0.12, 0.12))
    max_dense_reward = 4.0

    @property
    def wire_mid(self) -> float:
        """Distance from the axis of the wire link's origin (the wire's midpoint)."""
        return (self.post_radius + self.wire_length) / 2

    @property
    def loop_clear_radius(self) -> float:
        return self.loop_radius * math.cos(math.pi / self.loop_segments) - self.loop_tube

    def _build_fixture_carrier(self, builder, carrier):
        add_z_cylinder(carrier, 0.06, 0.01, [0, 0, 0.01], color=[0.3, 0.3, 0.33, 1])
        post_half = (self.wire_height + 0.02 - 0.02) / 2
        add_z_cylinder(carrier, self.post_radius, post_half, [0, 0, 0.02 + post_half], color=[0.2, 0.2, 0.22, 1])
        wire = builder.create_link_builder(carrier)
        wire.set_name("wire")
        wire.set_joint_name("wire_mount")
        mid = self.wire_mid
        wire.set_joint_properties("fixed", limits=[], pose_in_parent=sapien.Pose(p=[mid, 0, self.wire_height]),
                                  pose_in_child=sapien.Pose())
        add_polyline(wire, [[self.post_radius - mid, 0, 0], [self.wire_length - mid, 0, 0]], self.wire_radius,
                     WIRE_METAL)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        builder = self.scene.create_actor_builder()
        add_ring(builder, [0, 0, 0], self.loop_radius, self.loop_tube, color=[0.1, 0.35, 0.9, 1],
                 segments=self.loop_segments)
        hx = self.handle_half[0]
        add_box(builder, self.handle_half, sapien.Pose(p=[self.loop_radius + hx, 0, 0]), color=[0.15, 0.15, 0.15, 1])
        builder.initial_pose = sapien.Pose(p=[-0.2, 0, self.handle_half[2]])
        self.wand = builder.build(name="wand")
        self.wire = self.fixture.links_map["wire"]
        self.moving_target = self.wire
        # Capsule centre lines for the exact contact test: the loop's chord ends and the wire's.
        self._loop_points = torch.tensor(np.array(circle_points([0, 0, 0], self.loop_radius, self.loop_segments)),
                                         dtype=torch.float32, device=self.device)
        self._wire_ends = torch.tensor([[self.post_radius - self.wire_mid, 0, 0],
                                        [self.wire_length - self.wire_mid, 0, 0]], device=self.device)
        self._threaded = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self._touched = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            xyz = uniform_xyz(b, self.wand_region, self.handle_half[2])
            yaw = torch.empty(b).uniform_(-torch.pi / 4, torch.pi / 4)
            self.wand.set_pose(Pose.create_from_pq(xyz, yaw_quaternions(yaw)))
            self._threaded[env_idx] = False
            self._touched[env_idx] = False

    def loop_in_wire_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The loop's centre [B, 3] and normal [B, 3] in a frame on the turntable's axis at wire
        height with x along the wire, so that the centre's x is its distance along the wire from
        the axis."""
        local = self.wire.pose.inv() * self.wand.pose
        normal = local.to_transformation_matrix()[:, :3, 2]
        return local.p + torch.tensor([self.wire_mid, 0.0, 0.0], device=self.device), normal

    def _after_simulation_step(self):
        """Latch any loop-wire contact impulse of this physics substep (a knock can be over
        between control steps, so it is checked every substep)."""
        super()._after_simulation_step()
        forces = self.scene.get_pairwise_contact_forces(self.wand, self.wire)
        self._touched |= torch.linalg.norm(forces, dim=-1) > 0

    def loop_touches_wire(self) -> torch.Tensor:
        """[B] bool, geometrically exact: does any capsule of the loop touch the wire's capsule?
        (PhysX may resolve a resting overlap without a reported impulse.)"""
        ring = self._loop_points  # [S, 3] wand frame
        world = self.wand.pose.to_transformation_matrix()  # [B, 4, 4]
        pts = (world[:, None, :3, :3] @ ring[None, :, :, None])[..., 0] + world[:, None, :3, 3]  # [B, S, 3]
        a, b = pts, torch.roll(pts, -1, dims=1)
        wire = self.wire.pose.to_transformation_matrix()
        w = (wire[:, None, :3, :3] @ self._wire_ends[None, :, :, None])[..., 0] + wire[:, None, :3, 3]  # [B, 2, 3]
        dist = segment_distance(a, b, w[:, None, 0], w[:, None, 1])  # [B, S]
        return (dist <= self.loop_tube + self.wire_radius).any(dim=1)

    def evaluate(self):
        """Also advances the latched ``threaded`` flag; it is idempotent for a given sim state,
        so extra calls do not change it."""
        self._touched |= self.loop_touches_wire()
        center, normal = self.loop_in_wire_frame()
        along, radial = center[:, 0], torch.linalg.norm(center[:, 1:], dim=-1)
        inside = ((radial < self.loop_clear_radius - self.wire_radius) & (along > self.post_radius)
                  & (along < self.wire_length) & (normal[:, 0].abs() > self.min_alignment))
        in_start = along > self.wire_length - self.start_zone
        self._threaded = inside & (self._threaded | in_start)
        in_end = along < self.end_zone
        success = self._threaded & in_end & ~self._touched
        return dict(success=success, fail=self._touched.clone(), loop_on_wire=inside,
                    threaded=self._threaded.clone(), is_grasped=self.agent.is_grasping(self.wand))

    def get_state_dict(self):
        state = super().get_state_dict()
        state["task_flags"] = torch.stack([self._threaded, self._touched], dim=-1).float()
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        flags = state.pop("task_flags", None)
        if flags is not None:
            flags = torch.as_tensor(flags, device=self.device).reshape(-1, 2).bool()
            idx = slice(None) if env_idx is None else env_idx
            self._threaded[idx], self._touched[idx] = flags[:, 0], flags[:, 1]
        super().set_state_dict(state, env_idx)

    def wire_point(self, along: float) -> torch.Tensor:
        """[B, 3] world position of the wire's axis ``along`` metres out from the turntable axis."""
        local = torch.tensor([along - self.wire_mid, 0.0, 0.0], device=self.device)
        return (self.wire.pose * Pose.create_from_pq(local)).p

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            wand_pose=self.wand.pose.raw_pose,
            loop_in_wire_frame=self.loop_in_wire_frame()[0],
            threaded=info["threaded"],
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        handle = (self.wand.pose * Pose.create_from_pq(
            torch.tensor([self.loop_radius + self.handle_half[0], 0.0, 0.0], device=self.device))).p
        goal = torch.where(info["threaded"][:, None], self.wire_point(self.end_zone / 2),
                           self.wire_point(self.wire_length - self.start_zone / 2))
        reward = self._pick_and_deliver_reward(self.wand.pose.p, goal, info, grasp_p=handle)
        reward = reward + 0.5 * info["threaded"].float()
        reward[info["fail"]] = 0.0
        reward[info["success"]] = self.max_dense_reward
        return reward
