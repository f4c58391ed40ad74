"""Observations by replay: set the recorded env states of a demo file at the frames that need
them and render the four cameras there (rendering costs ~100x a state step on CPU, so demos are
collected in ``state`` mode and rendered afterwards, only where needed).

``observations.h5`` (beside ``trajectory.h5``), one group ``traj_i`` per episode with, for its F
frames (C = 4 cameras ``front, left, right, high``; H x W pixels):
- ``step`` [F] int32: env steps taken at the frame (0 = after reset); the env state is
  ``env_states[step]`` of the trajectory file.
- ``rgb`` [F, C, H, W, 3] uint8; ``depth`` [F, C, H, W] int16 millimetres (0 = no return);
  ``segmentation`` [F, C, H, W] int16 per-scene ids (the moving target's id is the group's
  ``target_id`` attribute).
- ``intrinsic_cv`` [F, C, 3, 3] and ``extrinsic_cv`` [F, C, 3, 4] (world -> OpenCV camera).
- ``qpos``, ``qvel`` [F, 9] (7 arm joints + 2 fingers, rad, m), ``tcp_pose`` [F, 7] and
  ``target_pose`` [F, 7] (world p xyz + q wxyz).
- attributes ``instruction``, ``seed``, ``target_id``, ``cameras``.
Frames (:func:`parse_frames`) are ``every:K`` (steps 0, K, 2K, ...; ``all`` is ``every:1``, the
world model's streams) or ``keyposes`` (step 0 and every keypose step). The default,
:data:`DEFAULT_FRAMES` = ``every:10``, is the closed loop's query spacing: with the loop querying
at steps 0, 10, 20, ..., every query step has a training frame, and the proprioception history
(t, t - 10, t - 20) reads rendered steps. It renders about 1 frame in 10 at ~200 ms a frame on a
2-core CPU (4 cameras at 128 px), 6-15 frames a demo.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
from mani_skill.trajectory.utils import index_dict
from tqdm import tqdm

from physmani_ms.atomic_io import atomic_path
from physmani_ms.tasks.base import CAMERA_NAMES

FRAME_CHOICES = ("every:K", "all", "keyposes")
DEFAULT_FRAMES = "every:10"
OBS_MODE = "rgb+depth+segmentation"


def make_render_env(env_id: str) -> gym.Env:
    return gym.make(env_id, obs_mode=OBS_MODE, control_mode="pd_joint_pos")


def observe(env: gym.Env, state: dict) -> dict[str, np.ndarray]:
    """Set one recorded env state (a dict of [D] arrays) and take the frame's observation."""
    task = env.unwrapped
    task.set_state_dict(batched_state(state))
    obs = task.get_obs()
    return frame_from_obs(task, obs)


def frame_from_obs(task, obs: dict) -> dict[str, np.ndarray]:
    """One frame's arrays (see the module docstring) from a ManiSkill rgb+depth+segmentation
    observation of env 0 of ``task``."""
    data, params = obs["sensor_data"], obs["sensor_param"]
    stack = lambda f: np.stack([f(c) for c in CAMERA_NAMES])  # noqa: E731
    agent = task.agent
    return dict(
        rgb=stack(lambda c: data[c]["rgb"][0].cpu().numpy()),
        depth=stack(lambda c: data[c]["depth"][0, ..., 0].cpu().numpy()).astype(np.int16),
        segmentation=stack(lambda c: data[c]["segmentation"][0, ..., 0].cpu().numpy()).astype(np.int16),
        intrinsic_cv=stack(lambda c: params[c]["intrinsic_cv"][0].cpu().numpy()).astype(np.float32),
        extrinsic_cv=stack(lambda c: params[c]["extrinsic_cv"][0].cpu().numpy()).astype(np.float32),
        qpos=agent.robot.get_qpos()[0].cpu().numpy().astype(np.float32),
        qvel=agent.robot.get_qvel()[0].cpu().numpy().astype(np.float32),
        tcp_pose=agent.tcp_pose.raw_pose[0].cpu().numpy().astype(np.float32),
        target_pose=task.moving_target.pose.raw_pose[0].cpu().numpy().astype(np.float32),
    )


def batched_state(value):
    """One recorded env state (nested dicts of [D] arrays) as a batch of one ([1, D] arrays),
    as ``set_state_dict`` takes it."""
    if isinstance(value, dict):
        return {k: batched_state(v) for k, v in value.items()}
    return np.asarray(value)[None]


def parse_frames(spec: str) -> str:
    """The canonical name of a frame choice: ``every:K`` (K >= 1; ``all`` is ``every:1``) or
    ``keyposes``; a one-line ValueError otherwise."""
    if spec == "all":
        return "every:1"
    if spec == "keyposes":
        return spec
    head, _, every = spec.partition(":")
    if head == "every" and every.isdigit() and int(every) >= 1:
        return f"every:{int(every)}"
    raise ValueError(f"invalid observations {spec!r}; allowed: every:K (K >= 1, e.g. {DEFAULT_FRAMES}), all, "
                     "keyposes or none")


def frame_steps(traj: h5py.Group, frames: str) -> np.ndarray:
    """The env steps to render for one episode (``frames`` as :func:`parse_frames` takes it)."""
    frames = parse_frames(frames)
    num_states = len(traj["actions"]) + 1
    if frames != "keyposes":
        return np.arange(0, num_states, int(frames.partition(":")[2]), dtype=np.int32)
    steps = np.concatenate([[0], traj["keyposes/step"][:]]).astype(np.int32)
    return np.unique(np.clip(steps, 0, num_states - 1))


def observations_done(task_dir: Path, frames: str, num_episodes: int) -> bool:
    """Is ``observations.h5`` already there, for these ``frames`` and as many episodes?"""
    path = Path(task_dir) / "observations.h5"
    if not path.exists():
        return False
    with h5py.File(path, "r") as f:
        return f.attrs.get("frames") in (frames, parse_frames(frames)) and f.attrs.get("episodes") == num_episodes


def replay_observations(task_dir: Path, frames: str = DEFAULT_FRAMES, progress: bool = True) -> Path:
    """Render ``observations.h5`` for the demos in ``task_dir/trajectory.h5`` (atomically)."""
    task_dir, frames = Path(task_dir), parse_frames(frames)
    meta = json.loads((task_dir / "trajectory.json").read_text())
    env_id = meta["env_info"]["env_id"]
    env = make_render_env(env_id)
    target_id = int(env.unwrapped.moving_target.per_scene_id[0])
    out_path = task_dir / "observations.h5"
    try:
        with h5py.File(task_dir / "trajectory.h5", "r") as src, atomic_path(out_path) as tmp, h5py.File(tmp, "w") as out:
            for episode in tqdm(meta["episodes"], desc=f"{env_id} observations", disable=not progress):
                name = f"traj_{episode['episode_id']}"
                traj = src[name]
                env.reset(seed=episode["episode_seed"])  # the scene's colours are drawn at reset, not in the state
                steps = frame_steps(traj, frames)
                rows = [observe(env, index_dict(traj["env_states"], int(s))) for s in steps]
                group = out.create_group(name)
                group.create_dataset("step", data=steps)
                for key in rows[0]:
                    data = np.stack([r[key] for r in rows])
                    compress = dict(compression="gzip", compression_opts=4) if data.dtype in (np.uint8, np.int16) else {}
                    group.create_dataset(key, data=data, **compress)
                group.attrs.update(instruction=episode.get("instruction", ""), seed=episode["episode_seed"],
                                   target_id=target_id, cameras=list(CAMERA_NAMES))
            out.attrs.update(frames=frames, episodes=len(meta["episodes"]))
    finally:
        env.close()
    return out_path
