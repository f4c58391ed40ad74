"""Posed RGB-D streams of PhysMani episodes, for the world model and its evaluation.

:func:`record_stream` runs one episode of a task in ``rgb+depth+segmentation`` mode and keeps
every control step's four-camera frame (:class:`RGBDFrame`, with segmentation). The moving
scene comes from the task; the arm follows a scripted slow sway in ``pd_joint_delta_pos`` (each
of joints 1, 2 and 4 a sinusoid of period ``ARM_PERIOD`` s), so that the stream also holds a
moving robot, as expert rollouts would. Frame k is at time k * dt (s), dt = the env's control
period (0.05 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import torch

from physmani_ms.tasks import check_env_ids
from physmani_ms.world_model.gaussians import RGBDFrame

ARM_PERIOD = 2.0  # s
ARM_JOINTS = (0, 1, 3)
ARM_AMPLITUDE = 0.3  # fraction of the delta-position action range (0.1 rad per step)


@dataclass
class Stream:
    env_id: str
    seed: int
    dt: float
    target_id: int  # segmentation id of the env's moving_target
    frames: list[RGBDFrame]

    def target_mask(self, k: int) -> torch.Tensor:
        """[C, H, W] bool: frame k's moving-target pixels."""
        return self.frames[k].segmentation == self.target_id


def scripted_arm_action(step: int, dt: float, action_dim: int) -> torch.Tensor:
    action = torch.zeros(action_dim)
    for i, joint in enumerate(ARM_JOINTS):
        action[joint] = ARM_AMPLITUDE * math.sin(2 * math.pi * step * dt / ARM_PERIOD + i * 2.1)
    return action


def record_stream(env_id: str, seed: int, num_frames: int) -> Stream:
    """``num_frames`` frames (reset plus ``num_frames - 1`` steps) of episode ``seed``."""
    check_env_ids([env_id])
    env = gym.make(env_id, obs_mode="rgb+depth+segmentation", control_mode="pd_joint_delta_pos", num_envs=1)
    try:
        obs, _ = env.reset(seed=seed)
        base = env.unwrapped
        dt = 1.0 / base.control_freq
        frames = [RGBDFrame.from_maniskill_obs(obs)]
        for step in range(num_frames - 1):
            obs, *_ = env.step(scripted_arm_action(step, dt, env.action_space.shape[-1]))
            frames.append(RGBDFrame.from_maniskill_obs(obs))
        return Stream(env_id, seed, dt, int(base.moving_target.per_scene_id[0]), frames)
    finally:
        env.close()
