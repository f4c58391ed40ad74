"""Dynamics features for the future-aware module: Gaussians (centres) and their six velocity
components, for training keyframes (cached on disk) and for live observations (evaluation).

Two sources (``PolicyConfig.dynamics``):
- ``oracle``: ``count`` of the observation's valid points, drawn without replacement by a
  generator seeded with the episode seed and the step (so a keyframe always gets the same ones),
  with :func:`~physmani_ms.policy.dynamics.oracle_components` at that env state. Cache:
  ``<task dir>/dynamics_oracle.h5``, one group ``traj_i`` per episode with ``step`` [F],
  ``gaussians`` [F, M, 3] and ``components`` [F, M, 6] for the F frames of ``observations.h5``;
  attribute ``count``. Computed by replaying the recorded env states in a ``state``-mode env (no
  rendering), written atomically, rebuilt only when missing or made with another count.
- ``world_model``: :class:`~physmani_ms.policy.dynamics.WorldModelDynamics` of a world-model
  config over every control step from reset up to the episode's last training frame, each
  frame rendered by replaying the recorded env state in ``pointcloud`` mode
  (``RGBDFrame.from_maniskill_pointcloud``), exactly as the closed loop runs it; at each training frame, its N Gaussians' centres and components. Cache
  (``physmani-ms wm-features``): ``<task dir>/dynamics_world_model_<config hash>/traj_i.h5``, one file
  per episode, with ``step`` [F], ``gaussians`` [F, N, 3] and ``components`` [F, N, 6], and
  attributes ``config`` (the ``WorldModelConfig`` as JSON), ``seconds`` (wall time of
  the episode), ``render_seconds``, ``update_ms`` (mean per update), ``updates`` and
  ``rollbacks``. Each file is written atomically, so a killed run resumes at its episode; a file
  made with another config is recomputed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
from mani_skill.trajectory.utils import index_dict
from tqdm import tqdm

from physmani_ms.atomic_io import atomic_path
from physmani_ms.config_overrides import config_key, config_to_dict
from physmani_ms.data.observations import batched_state
from physmani_ms.tasks.envs import make_task_env
from physmani_ms.policy.dynamics import WorldModelDynamics, oracle_components
from physmani_ms.policy.observation import PolicyObservation, from_keyframe
from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.config import WorldModelConfig, world_model_flags

CACHE = "dynamics_oracle.h5"
SOURCES = ("oracle", "world_model")


def world_model_dir(task_dir: Path, config: WorldModelConfig) -> Path:
    """The feature folder of one world-model config: named by its settings' hash (:func:`config_key`)."""
    return Path(task_dir) / f"dynamics_world_model_{config_key(config)}"


def oracle_dynamics(task, obs: PolicyObservation, count: int, seeds: list[int], step: int) -> PolicyObservation:
    """``obs`` (row b: env b of ``task``, whose episode seed is ``seeds[b]``) with ``gaussians``
    [B, count, 3] and ``components`` [B, count, 6] of ``task``'s current state."""
    picks = []
    for row, seed in enumerate(seeds):
        valid = torch.nonzero(obs.valid[row].reshape(-1).cpu()).squeeze(1)
        generator = torch.Generator().manual_seed(int(seed) * 100_003 + int(step))
        pick = valid[torch.randperm(len(valid), generator=generator)[:count]]
        picks.append(pick[torch.arange(count) % max(1, len(pick))])  # repeats only if too few points
    rows = torch.stack(picks)  # [B, count] flat pixel indices
    b = len(seeds)
    seg = torch.gather(obs.segmentation.reshape(b, -1).cpu(), 1, rows)
    xyz = obs.xyz.reshape(b, -1, 3)
    out = obs.select(list(range(b)))
    out.gaussians = torch.gather(xyz, 1, rows.to(xyz.device)[..., None].expand(-1, -1, 3)).float()
    out.components = oracle_components(task, seg).to(xyz.device)
    return out


def write_oracle_features(task_dir: Path, count: int, progress: bool = True) -> Path:
    """Build ``dynamics_oracle.h5`` of ``task_dir`` (see the module docstring) unless it is
    there with this ``count``; returns its path."""
    task_dir = Path(task_dir)
    path = task_dir / CACHE
    if path.exists():
        with h5py.File(path, "r") as f:
            if f.attrs.get("count") == count:
                return path
    meta = json.loads((task_dir / "trajectory.json").read_text())
    env = make_task_env(meta["env_info"]["env_id"])
    try:
        with h5py.File(task_dir / "trajectory.h5", "r") as trajs, h5py.File(task_dir / "observations.h5", "r") as obs, \
                atomic_path(path) as tmp, h5py.File(tmp, "w") as out:
            for episode in tqdm(meta["episodes"], desc=f"{task_dir.name} oracle features", disable=not progress):
                name = f"traj_{episode['episode_id']}"
                frames = obs[name]
                steps = frames["step"][:]
                centres, comps = [], []
                for f_index, step in enumerate(steps):
                    env.unwrapped.set_state_dict(batched_state(index_dict(trajs[name]["env_states"], int(step))))
                    sample = {k: frames[k][f_index] for k in ("rgb", "depth", "segmentation", "intrinsic_cv", "extrinsic_cv")}
                    sample["proprio_history"] = np.zeros((1, 8), dtype=np.float32)
                    feats = oracle_dynamics(env.unwrapped, from_keyframe(sample), count, [episode["episode_seed"]], int(step))
                    centres.append(feats.gaussians[0].numpy())
                    comps.append(feats.components[0].numpy())
                group = out.create_group(name)
                group.create_dataset("step", data=steps)
                group.create_dataset("gaussians", data=np.stack(centres).astype(np.float32))
                group.create_dataset("components", data=np.stack(comps).astype(np.float32))
            out.attrs["count"] = count
    finally:
        env.close()
    return path


def _needed_steps(trajs: h5py.File, frames: h5py.File, name: str) -> np.ndarray:
    """The env steps of an episode's training frames (``DemoDataset``'s samples of either
    action): its rendered frames before its last step."""
    last = len(trajs[name]["actions"])
    steps = frames[name]["step"][:]
    return steps[steps < last].astype(np.int64)


def _wm_file_matches(path: Path, config_json: str, steps: np.ndarray) -> bool:
    """The file exists, was made with this config and holds these steps."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("config") == config_json and np.array_equal(f["step"][:], steps)
    except (OSError, KeyError):
        return False


def write_world_model_features(task_dir: Path, config: WorldModelConfig, episode_ids: list[int] | None = None,
                               progress: bool = True) -> list[dict]:
    """World-model features of ``episode_ids`` (default: every episode of ``task_dir``), one
    file each (see the module docstring), skipping those already there with this
    config and these frames; returns each computed episode's cost (``episode``, ``seconds``, ``render_seconds``,
    ``update_ms``, ``updates``, ``rollbacks``)."""
    task_dir = Path(task_dir)
    meta = json.loads((task_dir / "trajectory.json").read_text())
    ids = None if episode_ids is None else set(episode_ids)
    wanted = [e for e in meta["episodes"] if ids is None or e["episode_id"] in ids]
    out_dir = world_model_dir(task_dir, config)
    config_json = json.dumps(config_to_dict(config), sort_keys=True)
    with h5py.File(task_dir / "trajectory.h5", "r") as trajs, h5py.File(task_dir / "observations.h5", "r") as frames:
        needs = {e["episode_id"]: _needed_steps(trajs, frames, f"traj_{e['episode_id']}") for e in wanted}
    todo = [e for e in wanted
            if not _wm_file_matches(out_dir / f"traj_{e['episode_id']}.h5", config_json, needs[e["episode_id"]])]
    costs = []
    if not todo:
        return costs
    out_dir.mkdir(parents=True, exist_ok=True)
    env = gym.make(meta["env_info"]["env_id"], obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        with h5py.File(task_dir / "trajectory.h5", "r") as trajs:
            for episode in tqdm(todo, desc=f"{task_dir.name} world-model features", disable=not progress):
                name = f"traj_{episode['episode_id']}"
                needed = needs[episode["episode_id"]]
                env.reset(seed=episode["episode_seed"])  # the scene's colours are drawn at reset, not in the state
                dynamics = WorldModelDynamics(config)
                centres, comps, update_ms, rollbacks, render_s = [], [], [], 0, 0.0
                start = time.perf_counter()
                for step in range(int(needed[-1]) + 1):
                    tick = time.perf_counter()
                    env.unwrapped.set_state_dict(batched_state(index_dict(trajs[name]["env_states"], step)))
                    frame = RGBDFrame.from_maniskill_pointcloud(env.unwrapped.get_obs())
                    render_s += time.perf_counter() - tick
                    report = dynamics.observe(frame, step, env.unwrapped)
                    if report is not None:
                        update_ms.append(report.ms)
                        rollbacks += report.rolled_back
                    if step in needed:
                        g, c = dynamics.features()
                        centres.append(g.numpy())
                        comps.append(c.numpy())
                cost = dict(episode=name, seconds=time.perf_counter() - start, render_seconds=render_s,
                            update_ms=float(np.mean(update_ms)) if update_ms else 0.0, updates=len(update_ms),
                            rollbacks=rollbacks)
                with atomic_path(out_dir / f"{name}.h5") as tmp, h5py.File(tmp, "w") as out:
                    out.create_dataset("step", data=needed)
                    out.create_dataset("gaussians", data=np.stack(centres).astype(np.float32))
                    out.create_dataset("components", data=np.stack(comps).astype(np.float32))
                    out.attrs["config"] = config_json
                    for key, value in cost.items():
                        if key != "episode":
                            out.attrs[key] = value
                costs.append(cost)
    finally:
        env.close()
    return costs


def load_features(task_dir: Path, episode: str, step: int, source: str = "oracle",
                  world_model: WorldModelConfig | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cached ``(gaussians [M, 3], components [M, 6])`` of one keyframe of ``source`` (with
    ``world_model``, of that config's features); a one-line error if the cache is corrupt or lacks it."""
    if source not in SOURCES:
        raise ValueError(f"invalid dynamics source {source!r}; allowed: {', '.join(SOURCES)}")
    task_dir = Path(task_dir)
    path, key = ((task_dir / CACHE, episode) if source == "oracle"
                 else (world_model_dir(task_dir, world_model) / f"{episode}.h5", None))
    if source == "world_model" and not path.exists():
        raise ValueError(f"no world-model features {str(path)!r}; run physmani-ms wm-features --data "
                         f"{str(task_dir.parent)!r} --env-ids {task_dir.name} {world_model_flags(world_model)}")
    try:
        with h5py.File(path, "r") as f:
            group = f[key] if key else f
            frame = int(np.searchsorted(group["step"][:], step))
            if frame >= len(group["step"]) or group["step"][frame] != step:
                raise KeyError(f"step {step}")
            return torch.from_numpy(group["gaussians"][frame]), torch.from_numpy(group["components"][frame])
    except (OSError, KeyError) as err:
        raise ValueError(f"corrupt feature cache {str(path)!r}: no {episode} ({err}); delete it to rebuild") from None


def cost_table(task_dirs: list[Path], config: WorldModelConfig) -> str:
    """Markdown: per task, the world-model feature cost over its cached episodes (from their
    files' attributes): episodes, mean seconds per episode, of which rendering, mean updates per
    episode, mean ms per update, rollbacks."""
    lines = ["| task | episodes | s / episode | render s / episode | updates / episode | ms / update | rollbacks |",
             "|---|---|---|---|---|---|---|"]
    for task_dir in task_dirs:
        attrs = []
        for path in sorted(world_model_dir(task_dir, config).glob("traj_*.h5")):
            with h5py.File(path, "r") as f:
                attrs.append(dict(f.attrs))
        if not attrs:
            continue
        mean = lambda key: float(np.mean([a[key] for a in attrs]))  # noqa: E731
        lines.append(f"| {Path(task_dir).name} | {len(attrs)} | {mean('seconds'):.1f} | {mean('render_seconds'):.1f} | "
                     f"{mean('updates'):.0f} | {mean('update_ms'):.0f} | {sum(int(a['rollbacks']) for a in attrs)} |")
    return "\n".join(lines)
