"""Shared scene of the Place Cup and Remove Cup groups: a mug tree on a turntable, and a mug.

Geometry (metres; frames z up):
- Rack: a post of radius 0.015 and height ``branch_height`` + 0.03 on the axis of a turntable
  (radius 0.1), with ``num_branches`` horizontal branches (capsules of radius 0.004, 0.1 m long,
  a knob of radius ``KNOB_RADIUS`` at the tip) at ``branch_height``, evenly spaced in yaw. Each branch
  is its own link (fixed joint, origin at the hanging point ``hang_distance`` out along it, x
  pointing outward) so it has its own segmentation id; branch 0 is red.
- Cup: origin at the bottom centre; a floor and 16 wall panels (inner radius 0.032, height 0.08)
  and a loop handle: a 12-capsule ring in the cup's xz-plane at the rim, on the +x side, whose
  hole (clear radius ~0.01 m, centre ``HANDLE_CENTER``) takes a branch.
- Hanging: a cup hangs with its y axis along the branch and the branch through the handle hole,
  pivoting on the top of the hole, so its centre of mass lies straight below the branch.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.structs.pose import Pose

from physmani_ms.tasks.base import RotatingPhysManiEnv
from physmani_ms.tasks.shapes import add_polyline, add_ring, add_tube_wall, add_z_cylinder

CUP_INNER_RADIUS = 0.032
CUP_WALL = 0.004
CUP_HEIGHT = 0.08
HANDLE_RING_RADIUS = 0.0135  # centre line
HANDLE_TUBE = 0.003
HANDLE_SEGMENTS = 12
HANDLE_CENTER = np.array([CUP_INNER_RADIUS + CUP_WALL + HANDLE_RING_RADIUS - 0.002, 0.0, 0.062])
BRANCH_RADIUS = 0.004
BRANCH_LENGTH = 0.1
POST_RADIUS = 0.015
KNOB_RADIUS = 0.006
"""The ball at each branch's tip: a cup's handle hole (clear radius ~0.010) passes it with 4 mm
to spare, which a handle held off-centre by the grasp's compliance can still hit."""
RACK_WOOD = [0.55, 0.38, 0.22, 1.0]
TARGET_RED = [0.85, 0.1, 0.1, 1.0]


def handle_clear_radius() -> float:
    """Radius of the largest circle through the handle's hole (the capsule chords sag inward)."""
    return HANDLE_RING_RADIUS * np.cos(np.pi / HANDLE_SEGMENTS) - HANDLE_TUBE


def build_cup(scene, name: str, color, initial_pose: sapien.Pose):
    builder = scene.create_actor_builder()
    add_z_cylinder(builder, CUP_INNER_RADIUS + CUP_WALL, CUP_WALL / 2, [0, 0, CUP_WALL / 2], color)
    add_tube_wall(builder, [0, 0, CUP_WALL], CUP_INNER_RADIUS, CUP_HEIGHT - CUP_WALL, CUP_WALL, color)
    add_ring(builder, HANDLE_CENTER, HANDLE_RING_RADIUS, HANDLE_TUBE, color, segments=HANDLE_SEGMENTS, normal="y")
    builder.initial_pose = initial_pose
    return builder.build(name=name)


class CupRackEnv(RotatingPhysManiEnv):
    """Base of Place Cup / Remove Cup: the rotating mug tree and one cup."""

    speed_range = (0.3, 0.6)
    fixture_center_range = ((0.1, 0.15), (-0.05, 0.05))
    turntable_radius = 0.1
    turntable_half_height = 0.01
    num_branches = 3
    branch_height = 0.22  # above the table
    hang_distance = 0.06  # along the branch from the post's surface
    cup_color = [0.95, 0.95, 0.92, 1.0]

    def _build_fixture_carrier(self, builder, carrier):
        h = self.turntable_half_height
        add_z_cylinder(carrier, self.turntable_radius, h, [0, 0, h], color=[0.3, 0.3, 0.33, 1])
        post_half = (self.branch_height + 0.03 - 2 * h) / 2
        add_z_cylinder(carrier, POST_RADIUS, post_half, [0, 0, 2 * h + post_half], color=RACK_WOOD)
        radial = POST_RADIUS + self.hang_distance  # each branch link's origin: its hanging point
        for k in range(self.num_branches):
            yaw = 2 * np.pi * k / self.num_branches
            branch = builder.create_link_builder(carrier)
            branch.set_name(f"branch_{k}")
            branch.set_joint_name(f"branch_{k}_mount")
            branch.set_joint_properties(
                "fixed", limits=[],
                pose_in_parent=sapien.Pose(p=[radial * np.cos(yaw), radial * np.sin(yaw), self.branch_height],
                                           q=[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
                pose_in_child=sapien.Pose(),
            )
            color = TARGET_RED if k == 0 else RACK_WOOD
            tip = BRANCH_LENGTH - self.hang_distance
            add_polyline(branch, [[-self.hang_distance - 0.005, 0, 0], [tip, 0, 0]], BRANCH_RADIUS, color)
            branch.add_sphere_collision(sapien.Pose(p=[tip, 0, 0]), radius=KNOB_RADIUS)
            branch.add_sphere_visual(sapien.Pose(p=[tip, 0, 0]), radius=KNOB_RADIUS,
                                     material=sapien.render.RenderMaterial(base_color=color))

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.cup = build_cup(self.scene, "cup", self.cup_color, sapien.Pose(p=[-0.2, 0, 0]))
        self.branches = [self.fixture.links_map[f"branch_{k}"] for k in range(self.num_branches)]
        body = self.cup._bodies[0]
        self._cup_com = torch.tensor(body.cmass_local_pose.p, dtype=torch.float32)

    # ------------------------------------------------------------------ geometry helpers
    def handle_center(self) -> torch.Tensor:
        """[B, 3] world position of the centre of the cup's handle hole."""
        handle = torch.tensor(HANDLE_CENTER, dtype=torch.float32, device=self.device)
        return (self.cup.pose * Pose.create_from_pq(handle)).p

    def branch_axis_distance(self, branch, point: torch.Tensor) -> torch.Tensor:
        """[B] distance from world ``point`` [B, 3] to the branch's centre line segment."""
        local = (branch.pose.inv() * Pose.create_from_pq(point)).p
        along = local[:, 0].clamp(-self.hang_distance, BRANCH_LENGTH - self.hang_distance)
        return torch.linalg.norm(local - torch.stack([along, torch.zeros_like(along), torch.zeros_like(along)], 1), dim=-1)

    def hanging_pose(self, branch_yaw: torch.Tensor, center: torch.Tensor) -> Pose:
        """World pose [b] of a cup hanging at ``hang_distance`` on a branch pointing along world
        yaw ``branch_yaw`` [b] from a rack whose axis stands at ``center`` [b, 3]."""
        b = len(branch_yaw)
        v = self._cup_com.to(self.device) - torch.tensor(HANDLE_CENTER, dtype=torch.float32, device=self.device)
        theta = torch.atan2(v[0], -v[2])  # about the cup's y: centre of mass straight below the hole
        psi = branch_yaw - np.pi / 2  # then about z: the cup's y along the branch
        q_y = torch.tensor([torch.cos(theta / 2), 0.0, torch.sin(theta / 2), 0.0], device=self.device).expand(b, 4)
        q_z = torch.stack([torch.cos(psi / 2), torch.zeros(b, device=self.device), torch.zeros(b, device=self.device),
                           torch.sin(psi / 2)], dim=1)
        rot = Pose.create_from_pq(q=q_z) * Pose.create_from_pq(q=q_y)
        radial = POST_RADIUS + self.hang_distance
        pivot = center.clone()
        pivot[:, 0] += radial * torch.cos(branch_yaw)
        pivot[:, 1] += radial * torch.sin(branch_yaw)
        pivot[:, 2] = self.branch_height + self.fixture_base_z
        hole = pivot - torch.tensor([0.0, 0.0, handle_clear_radius() - BRANCH_RADIUS], device=self.device)
        handle_world = (rot * Pose.create_from_pq(torch.tensor(HANDLE_CENTER, dtype=torch.float32,
                                                               device=self.device).expand(b, 3))).p
        return Pose.create_from_pq(hole - handle_world + rot.p, rot.q)

    def cup_hangs_on(self, branch) -> torch.Tensor:
        """[B] bool: the branch passes through the handle hole and the cup hangs free."""
        threaded = self.branch_axis_distance(branch, self.handle_center()) < handle_clear_radius()
        off_table = self.cup.pose.p[:, 2] > 0.05
        return threaded & off_table
