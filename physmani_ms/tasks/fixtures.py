"""Moving fixtures: fixed-root articulations whose driven joints follow a motion law.

Why an articulation: ManiSkill's batched ``Actor`` has no kinematic-target API and ``set_pose`` on
a kinematic actor teleports it, so nothing resting on it would be carried along. A driven joint
moves its link physically, and contact carries whatever rests on or in it.

Structures (all in the fixture's base frame, z up, metres):
- planar: ``base`` (fixed root, no collision) -> prismatic x -> ``slider_x`` -> prismatic y ->
  ``carrier``; joints ``{name}_x``, ``{name}_y``;
- rotary: ``base`` -> revolute about z -> ``carrier`` (a turntable); joint ``{name}_yaw``.
The carrier holds the fixture's shapes; a task may hang further links under it (a button cap, a
peg, a rack branch), with fixed joints where they only need their own segmentation id.

Driving: before every physics substep the task writes position targets (and velocity targets as
feed-forward) for the driven joints with :meth:`FixtureDrive.set_targets`. On the GPU sim
ManiSkill pushes drive targets to the device *before* ``_before_control_step`` and pushes velocity
targets only for robots whose controller sets them, so ``set_targets`` applies both itself.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import sapien
import torch
from mani_skill.utils.building.articulation_builder import ArticulationBuilder
from mani_skill.utils.structs import Articulation, Link
from sapien.wrapper.articulation_builder import LinkBuilder

# Drive gains of the prismatic joints (force mode), with the law's velocity as feed-forward.
# Damping-dominated on purpose: PhysX's TGS solver reports link velocities up to 20% low for very
# stiff position drives (measured here at 1e5 N/m), while 2e4 N/m with 1e4 N s/m tracks the law to
# ~1.5 mm and its velocity to ~2% of the speed, and still resists the robot (0.1 m/s of push
# costs 1 kN, 1 cm of static deflection 200 N).
DRIVE_STIFFNESS = 2e4
DRIVE_DAMPING = 1e4
DRIVE_MODE = "force"
SLIDER_MASS = 0.5  # kg, the collision-free intermediate link
TRAVEL_LIMIT = 1.0  # m, joint limit on either side; the motion laws stay well inside it

_Q_YAW_90 = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # wxyz, +90 deg about z
_Q_X_TO_Z = [np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0]  # wxyz, -90 deg about y
PLANAR_JOINTS = ("x", "y")
ROTARY_JOINTS = ("yaw",)


def _fixture_builder(scene, name: str, initial_pose: sapien.Pose) -> tuple[ArticulationBuilder, LinkBuilder]:
    """An articulation builder with its initial pose (needed for GPU stability) and root link."""
    builder: ArticulationBuilder = scene.create_articulation_builder()
    builder.initial_pose = initial_pose
    base = builder.create_link_builder()
    base.set_name(f"{name}_base")
    return builder, base


def _finish(builder: ArticulationBuilder, name: str) -> tuple[Articulation, Link]:
    articulation = builder.build(name=name, fix_root_link=True)
    return articulation, articulation.links_map[f"{name}_carrier"]


def build_planar_fixture(
    scene,
    name: str,
    build_carrier: Callable[[ArticulationBuilder, LinkBuilder], None],
    initial_pose: sapien.Pose,
) -> tuple[Articulation, Link]:
    """Build a driven planar fixture in every sub-scene; returns (articulation, carrier link).

    ``build_carrier(builder, carrier_link_builder)`` adds the carrier's shapes (and may add child
    links). The carrier frame coincides with the base frame when both joints are at zero.
    """
    builder, base = _fixture_builder(scene, name, initial_pose)
    slider = builder.create_link_builder(base)
    slider.set_name(f"{name}_slider_x")
    slider.set_mass_and_inertia(SLIDER_MASS, sapien.Pose(), np.full(3, 1e-3))
    slider.set_joint_name(f"{name}_x")
    slider.set_joint_properties(
        "prismatic", limits=[[-TRAVEL_LIMIT, TRAVEL_LIMIT]],
        pose_in_parent=sapien.Pose(), pose_in_child=sapien.Pose(),
    )

    carrier = builder.create_link_builder(slider)
    carrier.set_name(f"{name}_carrier")
    carrier.set_joint_name(f"{name}_y")
    carrier.set_joint_properties(
        "prismatic", limits=[[-TRAVEL_LIMIT, TRAVEL_LIMIT]],
        pose_in_parent=sapien.Pose(q=_Q_YAW_90), pose_in_child=sapien.Pose(q=_Q_YAW_90),
    )
    build_carrier(builder, carrier)
    return _finish(builder, name)


def build_rotary_fixture(
    scene,
    name: str,
    build_carrier: Callable[[ArticulationBuilder, LinkBuilder], None],
    initial_pose: sapien.Pose,
) -> tuple[Articulation, Link]:
    """Build a driven turntable in every sub-scene; returns (articulation, carrier link).

    The carrier turns about the base's z axis through its origin; at yaw 0 its frame coincides
    with the base frame. ``build_carrier`` as for :func:`build_planar_fixture`.
    """
    builder, base = _fixture_builder(scene, name, initial_pose)
    carrier = builder.create_link_builder(base)
    carrier.set_name(f"{name}_carrier")
    carrier.set_joint_name(f"{name}_yaw")
    # Revolute joints turn about their frame's x axis; point it up (+z). Unwrapped, so that the
    # angle (and its drive target) grows past +-pi without jumps.
    carrier.set_joint_properties(
        "revolute_unwrapped", limits=[[-np.inf, np.inf]],
        pose_in_parent=sapien.Pose(q=_Q_X_TO_Z), pose_in_child=sapien.Pose(q=_Q_X_TO_Z),
    )
    build_carrier(builder, carrier)
    return _finish(builder, name)


class FixtureDrive:
    """Batched position+velocity drive of a fixture's driven joints ``{name}_{joint}``."""

    def __init__(self, articulation: Articulation, name: str, joints: tuple[str, ...]):
        self.articulation = articulation
        self.joints = [articulation.joints_map[f"{name}_{j}"] for j in joints]
        for joint in self.joints:
            joint.set_drive_properties(stiffness=DRIVE_STIFFNESS, damping=DRIVE_DAMPING, mode=DRIVE_MODE)
        active = [j.name for j in articulation.get_active_joints()]
        self.qpos_index = torch.tensor([active.index(j.name) for j in self.joints])

    def qpos(self) -> torch.Tensor:
        """[B, J] current positions of the driven joints."""
        return self.articulation.get_qpos()[:, self.qpos_index.to(self.articulation.device)]

    def set_targets(self, pos: torch.Tensor, vel: torch.Tensor) -> None:
        """Write [B, J] position and velocity targets, and push them to the GPU sim if used."""
        art = self.articulation
        art.set_joint_drive_targets(pos, joints=self.joints)
        art.set_joint_drive_velocity_targets(vel, joints=self.joints)
        if art.scene.gpu_sim_enabled:
            art.scene.px.gpu_apply_articulation_target_position()
            art.scene.px.gpu_apply_articulation_target_velocity()

    def set_state(self, env_idx: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor) -> None:
        """Set the driven joints of envs ``env_idx`` to [b, J] ``pos`` with velocity ``vel``.

        Only for episode initialisation (ManiSkill applies it to the GPU sim after
        ``_initialize_episode``). Other active joints (e.g. a button cap) are set to zero.
        """
        art = self.articulation
        qpos = torch.zeros((len(env_idx), art.max_dof), device=art.device)
        qvel = torch.zeros_like(qpos)
        idx = self.qpos_index.to(art.device)
        qpos[:, idx] = pos
        qvel[:, idx] = vel
        art.set_qpos(qpos)
        art.set_qvel(qvel)
