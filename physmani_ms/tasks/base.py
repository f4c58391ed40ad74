"""Shared base of every PhysMani-Bench task: scene, cameras, clock, moving fixture, speed variants.

Conventions (all tasks)
- World frame: ManiSkill's table scene; z up, table top at z = 0, the Panda's base at
  (-0.615, 0, 0) facing +x. Metres, seconds, radians. Quaternions are wxyz (SAPIEN/ManiSkill).
- Clock: 100 Hz physics, 20 Hz control, so one ``env.step`` is 50 ms of simulated time.
  ``sim_time`` is ``elapsed_steps * 0.05`` per env.
- Moving fixture: every task has one planar fixture (``self.fixture``, see ``fixtures.py``)
  whose carrier follows a seeded motion law (``motion.py``). Drive targets are rewritten before
  every physics substep from the closed-form law, so the carrier's motion is physical and smooth.
- Speed: ``speed_scale`` multiplies the per-episode speed drawn from ``speed_range``. The normal
  variant defaults to 1, the High variant to ``HIGH_SPEED_SCALE``; everything else is identical.
- ``moving_target`` is the Actor or Link whose motion the robot must anticipate; its segmentation
  id is ``moving_target.per_scene_id``. The ``state``/``state_dict`` obs include its pose and
  velocity. ``moving_target_spin_axis`` (body frame) is the axis about which it is a solid of
  revolution, so that no camera sees it turn about it, or None (the world model's bounds,
  ``world_model_eval/forecast_bounds.py``).
- Batched: tensors have a leading env dim; step code has no per-env Python loops, so the GPU sim
  with ``num_envs > 1`` runs the same code as the CPU sim.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
import sapien
import torch
import torch.nn.functional as F
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from physmani_ms.tasks.fixtures import (
    PLANAR_JOINTS,
    ROTARY_JOINTS,
    FixtureDrive,
    build_planar_fixture,
    build_rotary_fixture,
)
from physmani_ms.tasks.motion import PlanarMotion, RotaryMotion, sample_planar_motion, sample_rotary_motion

NO_TABLE_CONTACT_BIT = 30
"""Collision-group-2 bit shared by the table and every fixture carrier: shapes sharing a
group-2 bit never collide (SAPIEN/PhysX filtering)."""

HIGH_SPEED_SCALE = 2.5
"""Speed multiplier of every High variant over its normal variant."""

ALL_ENV_IDS: list[str] = []
"""Every registered PhysMani env id, in registration order (normal, High, normal, High, ...)."""



def check_env_ids(env_ids) -> None:
    """Raise a one-line ``ValueError`` naming the first id that is not a PhysMani env id."""
    for env_id in env_ids:
        if env_id not in ALL_ENV_IDS:
            raise ValueError(f"unknown env id {env_id!r}; known: {', '.join(ALL_ENV_IDS)}")


PANDA_REST_QPOS = (0.0, -0.45, 0.0, -2.4, 0.0, 1.95, np.pi / 4, 0.04, 0.04)
"""Retracted start pose (TCP near (-0.2, 0, 0.38) m, gripper open, pointing down), so that the
moving fixtures never sweep through the arm while it waits."""
ROBOT_INIT_QPOS_NOISE = 0.02
"""rad, the default standard deviation of the start joints about :data:`PANDA_REST_QPOS` (ManiSkill's)."""

CAMERA_NAMES = ("front", "left", "right", "high")
# (eye, target) of the four fixed RGB-D cameras, in the world frame.
CAMERA_POSES = {
    "front": ([0.65, 0.0, 0.5], [-0.05, 0.0, 0.1]),
    "left": ([0.05, 0.8, 0.55], [0.0, 0.0, 0.1]),
    "right": ([0.05, -0.8, 0.55], [0.0, 0.0, 0.1]),
    "high": ([0.35, 0.0, 1.0], [0.0, 0.0, 0.0]),
}



def fixed_camera_configs(size: int = 128) -> list[CameraConfig]:
    """The four fixed RGB-D cameras (front, left, right, high): 60 deg FOV, near 0.01 m, far 10 m."""
    return [
        CameraConfig(name, sapien_utils.look_at(eye, target), size, size, np.deg2rad(60), 0.01, 10)
        for name, (eye, target) in CAMERA_POSES.items()
    ]


# Distractor palette (RGBA); pure red is reserved for targets.
DISTRACTOR_COLORS = torch.tensor(
    [
        [0.1, 0.7, 0.2, 1.0],  # green
        [0.15, 0.3, 0.9, 1.0],  # blue
        [0.95, 0.85, 0.1, 1.0],  # yellow
        [0.6, 0.2, 0.8, 1.0],  # purple
        [1.0, 0.5, 0.05, 1.0],  # orange
        [0.1, 0.8, 0.85, 1.0],  # cyan
        [0.9, 0.9, 0.9, 1.0],  # white
    ]
)


class PhysManiEnv(BaseEnv):
    """Base class; a task subclasses it, builds its fixture carrier and objects, and evaluates."""

    SUPPORTED_ROBOTS = ["panda"]
    agent: Panda

    # The fixture: how it is built, which joints are driven, which law they follow.
    fixture_builder = staticmethod(build_planar_fixture)
    fixture_joints = PLANAR_JOINTS
    motion_law = PlanarMotion
    # Motion of the fixture (normal variant). Subclasses tune these.
    speed_range: tuple[float, float] = (0.06, 0.12)  # m/s, carrier speed
    amplitude_range: tuple[float, float] = (0.08, 0.14)  # m, half-stroke / circle radius
    motion_patterns: tuple[str, ...] = ("linear", "circular")
    motion_accel: float = 2.0  # m/s^2, deceleration of linear turnarounds
    fixture_center_range: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.08), (-0.08, 0.08))
    fixture_base_z: float = 0.001  # m, carrier bottom sits 1 mm above the table
    default_speed_scale: float = 1.0
    moving_target_spin_axis: tuple[float, float, float] | None = None  # body frame; module docstring

    camera_size: int = 128
    human_camera_size: int = 512

    def __init__(
        self,
        *args,
        robot_uids: str = "panda",
        speed_scale: float | None = None,
        robot_init_qpos_noise: float = ROBOT_INIT_QPOS_NOISE,
        **kwargs,
    ):
        if robot_uids not in self.SUPPORTED_ROBOTS:
            raise ValueError(
                f"unsupported robot_uids {robot_uids!r} for {type(self).__name__}; supported: "
                + ", ".join(repr(r) for r in self.SUPPORTED_ROBOTS)
            )
        speed_scale = self.default_speed_scale if speed_scale is None else speed_scale
        if not (isinstance(speed_scale, (int, float)) and math.isfinite(speed_scale) and speed_scale > 0):
            raise ValueError(f"invalid speed_scale {speed_scale!r}; allowed: a finite number > 0")
        self.speed_scale = float(speed_scale)
        self.robot_init_qpos_noise = robot_init_qpos_noise
        # ManiSkill's default render device is "sapien_cuda", from which it falls back with a
        # warning at every env creation where no CUDA device exists: ask for the CPU one there.
        kwargs.setdefault("render_backend", "gpu" if torch.cuda.is_available() else "cpu")
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=20)

    @property
    def _default_sensor_configs(self):
        return fixed_camera_configs(self.camera_size)

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.55, 0.5, 0.55], [-0.12, 0.0, 0.12])
        size = self.human_camera_size
        return CameraConfig("render_camera", pose, size, size, 1.0, 0.01, 10)

    # ------------------------------------------------------------------ scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        """Table and moving fixture; subclasses call this first, then add their objects."""
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.fixture, self.fixture_carrier = self.fixture_builder(
            self.scene, "fixture", self._build_fixture_carrier,
            initial_pose=sapien.Pose(p=[0, 0, self.fixture_base_z]),
        )
        self.fixture_drive = FixtureDrive(self.fixture, "fixture", self.fixture_joints)
        # The carrier glides 1 mm above the table; never let the two touch (no friction drag).
        for actor in (self.table_scene.table, self.fixture_carrier):
            actor.set_collision_group_bit(group=2, bit_idx=NO_TABLE_CONTACT_BIT, bit=1)
        self._motion_params = torch.zeros((self.num_envs, self.motion_law.num_fields()), device=self.device)
        self._time_offset = torch.zeros(self.num_envs, device=self.device)  # set by set_state_dict
        # World position of the fixture's base, [B, 3] (its root pose, cached for initialisation).
        self.fixture_center = torch.zeros((self.num_envs, 3), device=self.device)

    def _build_fixture_carrier(self, builder, carrier) -> None:
        """Add the carrier's collision and visual shapes (frame: carrier, z up from its bottom)."""
        raise NotImplementedError

    def build_recolorable(self, build: Callable[[int], Actor], name: str) -> Actor:
        """Build one actor per sub-scene with ``build(scene_idx)`` (each with its own render
        material, so colours can differ between envs) and merge them under ``name``."""
        return Actor.merge([build(i) for i in range(self.num_envs)], name=name)

    def recolor(self, actor: Actor, env_idx: torch.Tensor, rgba: torch.Tensor) -> None:
        """Set the base colour of a recolorable actor in envs ``env_idx`` to [b, 4] ``rgba``.

        Render materials are per-entity Python objects, so this loops over the reset envs; it
        runs at episode initialisation only, never in step code. Without a renderer it does nothing.
        """
        if not self.scene.can_render():
            return
        for i, color in zip(env_idx.tolist(), rgba.tolist()):
            body = actor._objs[i].find_component_by_type(sapien.render.RenderBodyComponent)
            for shape in body.render_shapes:
                shape.material.base_color = color

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        """Robot start pose, fixture centre and motion law; subclasses call this first."""
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            qpos = torch.tensor(PANDA_REST_QPOS) + self.robot_init_qpos_noise * torch.randn((b, 9))
            qpos[:, -2:] = PANDA_REST_QPOS[-1]
            self.agent.reset(qpos)
            center = uniform_xyz(b, self.fixture_center_range, self.fixture_base_z)
            self.fixture.set_root_pose(Pose.create_from_pq(p=center))
            self.fixture_center[env_idx] = center
            motion = self._sample_motion(b)
            self._motion_params[env_idx] = motion.to_tensor()
            self._time_offset[env_idx] = 0.0
            pos, vel = motion.state(torch.zeros(b))
            self.fixture_drive.set_state(env_idx, pos, vel)

    def _sample_motion(self, b: int) -> PlanarMotion:
        """Draw ``b`` planar laws from the class's ranges and this env's ``speed_scale``."""
        return sample_planar_motion(
            b, patterns=self.motion_patterns, amplitude_range=self.amplitude_range,
            speed_range=self.speed_range, speed_scale=self.speed_scale,
            accel=self.motion_accel, device=self.device,
        )

    def _carrier_offset(self, pos: torch.Tensor, vel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Carrier origin displacement and velocity [..., B, 3] in the fixture's base frame for
        driven-joint positions/velocities [..., B, J]."""
        return F.pad(pos, (0, 1)), F.pad(vel, (0, 1))

    @property
    def motion(self) -> PlanarMotion | RotaryMotion:
        """The per-env motion law of the fixture's driven joints."""
        return self.motion_law.from_tensor(self._motion_params.clone())

    @property
    def sim_time(self) -> torch.Tensor:
        """[B] seconds of simulated time since the episode started: the motion law's clock.
        Part of the env state, so ``set_state_dict`` restores it whatever ``elapsed_steps`` is."""
        return self.elapsed_steps.float() * self.control_timestep + self._time_offset

    def fixture_offset_at(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Carrier origin displacement [B, 3] and velocity [B, 3] in the world frame at time
        ``t`` (seconds, [B]) relative to the fixture's base, from the closed-form motion law
        (zero for a turntable, whose origin stays on its axis)."""
        offset, velocity = self._carrier_offset(*self.motion.state(t))
        rot = self.fixture.root.pose.to_transformation_matrix()[:, :3, :3]
        return (rot @ offset[..., None])[..., 0], (rot @ velocity[..., None])[..., 0]

    def _before_control_step(self):
        """Evaluate the law at the end of each physics substep of this control step at once."""
        substeps = torch.arange(1, self._sim_steps_per_control + 1, device=self.device)
        t = self.sim_time[None, :] + substeps[:, None] * self.sim_timestep  # [S, B]
        self._substep_targets = self.motion.state(t)  # two [S, B, 2]
        self._substep = 0

    def _before_simulation_step(self):
        """Drive the fixture to the law's state at the end of this physics substep."""
        pos, vel = self._substep_targets
        self.fixture_drive.set_targets(pos[self._substep], vel[self._substep])
        self._substep += 1

    # ------------------------------------------------------------------ state and obs
    def get_state_dict(self):
        """ManiSkill's sim state plus the per-env motion law and its clock ([B, 1] s), so that
        setting env states restores the fixture's future motion too."""
        state = super().get_state_dict()
        state["task_motion"] = self._motion_params.clone()
        state["task_time"] = self.sim_time[:, None].clone()
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        motion, clock = state.pop("task_motion", None), state.pop("task_time", None)
        idx = slice(None) if env_idx is None else env_idx
        if motion is not None:
            motion = torch.as_tensor(motion, device=self.device, dtype=torch.float32)
            self._motion_params[idx] = motion.reshape(-1, self._motion_params.shape[1])
        if clock is not None:
            clock = torch.as_tensor(clock, device=self.device, dtype=torch.float32).reshape(-1)
            self._time_offset[idx] = clock - self.elapsed_steps[idx].float() * self.control_timestep
        super().set_state_dict(state, env_idx)
        # The fixture's root pose is part of the sim state; keep its cached centre in step.
        self.fixture_center[:] = self.fixture.root.pose.p

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp_pose.raw_pose)
        if "state" in self.obs_mode:
            target = self.moving_target
            obs.update(
                target_pose=target.pose.raw_pose,
                target_linear_velocity=target.linear_velocity,
                target_angular_velocity=target.angular_velocity,
            )
            obs.update(self._get_task_state_obs(info))
        return obs

    def _get_task_state_obs(self, info: dict) -> dict:
        """Task-specific privileged observations (state modes only)."""
        return {}

    # ------------------------------------------------------------------ rewards
    max_dense_reward: float = 1.0

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs=obs, action=action, info=info) / self.max_dense_reward

    def _pick_and_deliver_reward(
        self, obj_p: torch.Tensor, goal_p: torch.Tensor, info: dict, grasp_p: torch.Tensor | None = None
    ) -> torch.Tensor:
        """ManiSkill-style staged reward, in [0, 3] plus ``max_dense_reward`` on success:
        reach the grasp point (1 - tanh(5 d_tcp)), grasp (+1), bring the object point ``obj_p``
        to ``goal_p`` while grasped (1 - tanh(5 d_goal)). All points are [B, 3] world positions;
        ``grasp_p`` defaults to ``obj_p``."""
        grasp_p = obj_p if grasp_p is None else grasp_p
        reach = 1 - torch.tanh(5 * torch.linalg.norm(grasp_p - self.agent.tcp_pose.p, dim=-1))
        grasped = info["is_grasped"].float()
        deliver = 1 - torch.tanh(5 * torch.linalg.norm(goal_p - obj_p, dim=-1))
        reward = reach + grasped + grasped * deliver
        reward[info["success"]] = self.max_dense_reward
        return reward


class RotatingPhysManiEnv(PhysManiEnv):
    """Base of the rotating task groups: the fixture is a turntable (revolute joint about z)
    turning at a constant, seeded angular speed ``speed_range`` (rad/s) times ``speed_scale``, in
    a seeded direction drawn from ``rotation_directions``, from a uniform start angle."""

    fixture_builder = staticmethod(build_rotary_fixture)
    fixture_joints = ROTARY_JOINTS
    motion_law = RotaryMotion
    speed_range: tuple[float, float] = (0.3, 0.6)  # rad/s
    rotation_directions: tuple[float, ...] = (-1.0, 1.0)
    fixture_center_range = ((0.05, 0.1), (-0.05, 0.05))

    def _sample_motion(self, b: int) -> RotaryMotion:
        return sample_rotary_motion(b, speed_range=self.speed_range, speed_scale=self.speed_scale,
                                    directions=self.rotation_directions, device=self.device)

    def _carrier_offset(self, pos, vel):
        zeros = torch.zeros((*pos.shape[:-1], 3), device=pos.device)
        return zeros, zeros

    def fixture_yaw_at(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Turntable yaw [B] (rad) and yaw rate [B] (rad/s) at time ``t`` ([B], seconds)."""
        yaw, rate = self.motion.state(t)
        return yaw[..., 0], rate[..., 0]


def uniform_xyz(b: int, region, z: float) -> torch.Tensor:
    """[b, 3] points with x, y uniform in ``region`` = ((x_lo, x_hi), (y_lo, y_hi)) and height
    ``z``, drawn with the global torch RNG (x first, then y) on the current default device."""
    (x_lo, x_hi), (y_lo, y_hi) = region
    xyz = torch.zeros((b, 3))
    xyz[:, 0] = torch.empty(b).uniform_(x_lo, x_hi)
    xyz[:, 1] = torch.empty(b).uniform_(y_lo, y_hi)
    xyz[:, 2] = z
    return xyz


def in_local_box(actor_pose: Pose, frame: Pose, low, high) -> torch.Tensor:
    """[B] bool: is the actor's origin inside the axis-aligned box [low, high] of ``frame``?"""
    local = (frame.inv() * actor_pose).p
    low = torch.as_tensor(low, device=local.device)
    high = torch.as_tensor(high, device=local.device)
    return ((local >= low) & (local <= high)).all(dim=-1)


def register_speed_variants(name: str, max_episode_steps: int):
    """Class decorator: registers ``PhysMani{name}-v1`` and ``PhysMani{name}High-v1``.

    The High variant is a subclass that only changes ``default_speed_scale``.
    """

    def decorate(cls):
        high = type(f"{cls.__name__.removesuffix('Env')}HighEnv", (cls,), {
            "default_speed_scale": HIGH_SPEED_SCALE,
            "__doc__": cls.__doc__,
            "__module__": cls.__module__,
        })
        for env_id, env_cls in ((f"PhysMani{name}-v1", cls), (f"PhysMani{name}High-v1", high)):
            register_env(env_id, max_episode_steps=max_episode_steps)(env_cls)
            ALL_ENV_IDS.append(env_id)
        cls.high_variant = high
        return cls

    return decorate
