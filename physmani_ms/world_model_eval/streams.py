"""Posed RGB-D streams of PhysMani episodes, with the simulator's body poses as ground truth.

:func:`record_stream` keeps every control step's four-camera frame (:class:`RGBDFrame`, with
segmentation) of one episode, and, per frame, the world pose of every body that has a
segmentation id (each actor and each robot link), so that forecasts can be scored against the
truth (:mod:`ground_truth`). Two kinds of stream (``STREAM_KINDS``):

- ``expert`` (the default): the task's scripted expert does the task in ``state`` mode (the way
  demos are collected, :mod:`physmani_ms.experts`); its env states are then replayed in
  ``obs_mode="pointcloud"``, after a reset with the same seed (the scene's colours are drawn at
  reset, not held in the state), and each frame is ``RGBDFrame.from_maniskill_pointcloud`` of
  that observation, as the closed loop sees it. When the expert finishes early, the stream holds
  its last action until it has ``num_frames`` frames. It also keeps the robot's joints at every
  frame and the arm's ``pd_joint_pos`` target of every step, ``PLAN_STEPS`` steps past the last
  frame too, from which :func:`robot_plans` gives each frame's plan of the links
  (``WorldModel.predict(h, robot=...)``, ``wm-eval``'s ``ours_action``).
- ``scripted``: ``rgb+depth+segmentation`` observations while the arm follows a slow sway in
  ``pd_joint_delta_pos`` (each of joints 1, 2 and 4 a sinusoid of period ``ARM_PERIOD`` s).

Frame k is at time k * dt (s), dt = the env's control period (0.05 s). Poses are [7] world
``p xyz`` (m) then ``q wxyz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch

from physmani_ms.atomic_io import atomic_path
from physmani_ms.tasks import check_env_ids
from physmani_ms.world_model.gaussians import RGBDFrame

STREAM_KINDS = ("expert", "scripted")
ARM_PERIOD = 2.0  # s
ARM_JOINTS = (0, 1, 3)
ARM_AMPLITUDE = 0.3  # fraction of the delta-position action range (0.1 rad per step)
PLAN_STEPS = 10  # the expert's actions kept past a stream's last frame: a plan's longest horizon


@dataclass
class Stream:
    """One episode's frames and truth: ``body_ids`` [B] segmentation ids and ``poses`` [F, B, 7]
    their world poses at each of the F frames; ``robot_ids`` the ids among them of the robot's
    links, whose poses a controller knows (:meth:`robot_poses`)."""

    env_id: str
    seed: int
    dt: float
    target_id: int  # segmentation id of the env's moving_target
    frames: list[RGBDFrame]
    body_ids: torch.Tensor | None = None
    poses: torch.Tensor | None = None
    robot_ids: torch.Tensor | None = None
    joints: torch.Tensor | None = None  # [F, 9] the robot's joints (rad; fingers m) at each frame
    actions: torch.Tensor | None = None  # [F - 1 + PLAN_STEPS, 7] the arm's target sent at frame k (taking it to k + 1)

    def target_mask(self, k: int) -> torch.Tensor:
        """[C, H, W] bool: frame k's moving-target pixels."""
        return self.frames[k].segmentation == self.target_id

    def body_poses(self, k: int, ids: torch.Tensor) -> torch.Tensor:
        """[M, 7] frame k's pose of the body of each segmentation id in ``ids`` [M]."""
        if self.poses is None:
            raise ValueError(f"stream {self.env_id} seed {self.seed} has no recorded body poses")
        lookup = {int(b): i for i, b in enumerate(self.body_ids)}
        missing = sorted({int(i) for i in ids.unique()} - set(lookup))
        if missing:
            raise ValueError(f"segmentation ids {missing} have no recorded body; recorded: {sorted(lookup)}")
        return self.poses[k][torch.tensor([lookup[int(i)] for i in ids], dtype=torch.long)]

    def still_ids(self, tol: float = 1e-3) -> torch.Tensor:
        """The segmentation ids of the bodies that never move over the stream: each frame's pose
        within ``tol`` (m, and rad of turn) of frame 0's."""
        if self.poses is None:
            raise ValueError(f"stream {self.env_id} seed {self.seed} has no recorded body poses")
        moved = torch.linalg.norm(self.poses[:, :, :3] - self.poses[:1, :, :3], dim=-1)
        cos = (self.poses[:, :, 3:] * self.poses[:1, :, 3:]).sum(-1).abs().clamp(max=1.0)
        still = ((moved <= tol) & (2 * torch.acos(cos) <= tol)).all(0)
        return self.body_ids[still]

    def robot_poses(self, k: int) -> dict[int, torch.Tensor]:
        """Frame k's pose [7] of each robot link, by segmentation id (``WorldModel``'s ``known_poses``)."""
        if self.robot_ids is None:
            raise ValueError(f"stream {self.env_id} seed {self.seed} has no recorded robot link ids")
        return dict(zip(self.robot_ids.tolist(), self.body_poses(k, self.robot_ids)))

    def known_poses(self, k: int, config) -> dict[int, torch.Tensor] | None:
        """What a world model with ``config`` takes as ``known_poses`` at frame k: the robot's
        link poses (:meth:`robot_poses`) if ``config.known_poses``, else None."""
        return self.robot_poses(k) if config.known_poses else None


def body_poses(task) -> tuple[torch.Tensor, torch.Tensor]:
    """Env 0's segmentation ids [B] (sorted) and their bodies' world poses [B, 7] now."""
    ids = sorted(i for i in task.segmentation_id_map if i > 0)
    poses = torch.stack([task.segmentation_id_map[i].pose.raw_pose[0].float().cpu() for i in ids])
    return torch.tensor(ids), poses


def robot_ids(task) -> torch.Tensor:
    """Env 0's segmentation ids of the robot's links."""
    return torch.tensor(sorted(int(link.per_scene_id[0]) for link in task.agent.robot.links))


def scripted_arm_action(step: int, dt: float, action_dim: int) -> torch.Tensor:
    action = torch.zeros(action_dim)
    for i, joint in enumerate(ARM_JOINTS):
        action[joint] = ARM_AMPLITUDE * math.sin(2 * math.pi * step * dt / ARM_PERIOD + i * 2.1)
    return action


def record_stream(env_id: str, seed: int, num_frames: int, kind: str = "expert") -> Stream:
    """``num_frames`` frames (reset plus ``num_frames - 1`` steps) of episode ``seed``."""
    check_env_ids([env_id])
    if kind not in STREAM_KINDS:
        raise ValueError(f"unknown stream {kind!r}; allowed: {', '.join(STREAM_KINDS)}")
    if kind == "expert":
        return _replay(env_id, seed, *expert_states(env_id, seed, num_frames))
    env = gym.make(env_id, obs_mode="rgb+depth+segmentation", control_mode="pd_joint_delta_pos", num_envs=1)
    try:
        obs, _ = env.reset(seed=seed)
        task = env.unwrapped
        dt = 1.0 / task.control_freq
        frames, poses = [RGBDFrame.from_maniskill_obs(obs)], [body_poses(task)[1]]
        for step in range(num_frames - 1):
            obs, *_ = env.step(scripted_arm_action(step, dt, env.action_space.shape[-1]))
            frames.append(RGBDFrame.from_maniskill_obs(obs))
            poses.append(body_poses(task)[1])
        return Stream(env_id, seed, dt, int(task.moving_target.per_scene_id[0]), frames, body_poses(task)[0],
                      torch.stack(poses), robot_ids(task))
    finally:
        env.close()


class _Full(Exception):
    """Raised by :class:`_StateRecorder` once it holds the states it was asked for."""


class _StateRecorder(gym.Wrapper):
    """Keeps the env state after every step (and after reset) up to ``limit`` states, and every
    step's arm target; stops the episode once it has ``limit`` states and ``extra`` more targets."""

    def __init__(self, env: gym.Env, limit: int, extra: int):
        super().__init__(env)
        self.limit, self.extra, self.states, self.actions, self.last_action = limit, extra, [], [], None

    def keep(self) -> None:
        if len(self.states) < self.limit:
            self.states.append(_clone(self.env.unwrapped.get_state_dict()))
        if len(self.states) >= self.limit and len(self.actions) >= self.limit - 1 + self.extra:
            raise _Full

    def step(self, action):
        out = self.env.step(action)
        self.last_action = action
        self.actions.append(torch.as_tensor(action, dtype=torch.float32).reshape(-1)[:7].clone())
        self.keep()
        return out


def _clone(state):
    return {k: _clone(v) for k, v in state.items()} if isinstance(state, dict) else state.clone()


def expert_states(env_id: str, seed: int, num_frames: int) -> tuple[list[dict], torch.Tensor]:
    """The env states (batched dicts, as ``set_state_dict`` takes them) of the first
    ``num_frames`` frames of the expert's episode ``seed``, and the arm targets [num_frames - 1 +
    PLAN_STEPS, 7] of its steps from frame 0 on."""
    from physmani_ms.experts import expert_for
    from physmani_ms.tasks.envs import make_task_env

    env = _StateRecorder(make_task_env(env_id), num_frames, PLAN_STEPS)
    try:
        env.reset(seed=seed)
        env.keep()
        expert_for(env_id)(env).run()
        while True:  # the expert is done: hold its last command
            _, _, _, truncated, _ = env.step(env.last_action)
            if bool(truncated):
                raise ValueError(f"{env_id} seed {seed}: the episode ends after {len(env.states)} frames and "
                                 f"{len(env.actions)} steps; asked for {num_frames} frames and "
                                 f"{num_frames - 1 + PLAN_STEPS} steps")
    except _Full:
        return env.states, torch.stack(env.actions)
    finally:
        env.close()


def _replay(env_id: str, seed: int, states: list[dict], actions: torch.Tensor) -> Stream:
    """Render ``states`` of episode ``seed`` as ManiSkill point-cloud observations; the stream
    keeps the expert's arm targets ``actions``."""
    env = gym.make(env_id, obs_mode="pointcloud", control_mode="pd_joint_pos", num_envs=1)
    try:
        env.reset(seed=seed)
        task = env.unwrapped
        frames, poses, joints = [], [], []
        for state in states:
            task.set_state_dict(state)
            frames.append(RGBDFrame.from_maniskill_pointcloud(task.get_obs()))
            poses.append(body_poses(task)[1])
            joints.append(task.agent.robot.get_qpos()[0].float().cpu())
        return Stream(env_id, seed, 1.0 / task.control_freq, int(task.moving_target.per_scene_id[0]), frames,
                      body_poses(task)[0], torch.stack(poses), robot_ids(task), torch.stack(joints), actions)
    finally:
        env.close()


def cached_stream(cache_dir: Path, env_id: str, seed: int, num_frames: int) -> Stream:
    """:func:`record_stream`'s expert stream, kept as ``<cache_dir>/<env_id>_seed<S>_f<frames>.pt``
    (written atomically) and read back on a rerun."""
    path = Path(cache_dir) / f"{env_id}_seed{seed}_f{num_frames}.pt"
    if path.exists() and (stream := torch.load(path, weights_only=False)).actions is not None:
        return stream  # a stream recorded before actions were kept is recorded again
    stream = record_stream(env_id, seed, num_frames)
    with atomic_path(path) as tmp:
        torch.save(stream, tmp)
    return stream


def robot_plans(stream: Stream, horizon: int) -> list[dict[int, torch.Tensor]]:
    """For each frame k of an expert stream, the robot's plan of its next ``horizon`` steps
    (``WorldModel.predict(horizon, robot=...)``): each link's world poses [horizon + 1, 7] by
    ``ArmPlanner.planned_link_poses`` from the frame's joints and the expert's targets, those it
    had sent (up to two) and the next ``horizon``."""
    from physmani_ms.experts.planning import ArmPlanner
    from physmani_ms.tasks.envs import make_task_env

    if stream.actions is None or stream.joints is None:
        raise ValueError(f"stream {stream.env_id} seed {stream.seed} has no recorded actions; allowed: an expert stream")
    if len(stream.actions) < len(stream.frames) - 1 + horizon:
        raise ValueError(f"stream {stream.env_id} seed {stream.seed} keeps {len(stream.actions) - len(stream.frames) + 1} "
                         f"actions past its last frame; a horizon of {horizon} needs that many (allowed: <= PLAN_STEPS)")
    env = make_task_env(stream.env_id)
    try:
        env.reset(seed=stream.seed)
        planner = ArmPlanner(env.unwrapped)
        plans = []
        for k, joints in enumerate(stream.joints):
            sent = stream.actions[max(0, k - 2):k] if k > 0 else joints[None, :7]
            plan = planner.planned_link_poses(joints.numpy(), sent.numpy(), stream.actions[k:k + horizon].numpy())
            plans.append({link: torch.as_tensor(poses, dtype=torch.float32) for link, poses in plan.items()})
        return plans
    finally:
        env.close()
