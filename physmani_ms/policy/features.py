"""Dynamics features for the future-aware module: Gaussians (centres) and their six velocity
components, for training keyframes (cached on disk) and for live observations (evaluation).

The ``oracle`` source's Gaussians are ``count`` of the observation's valid points, drawn without
replacement by a generator seeded with the episode seed and the step (so a keyframe always gets
the same ones), with :func:`~physmani_ms.policy.dynamics.oracle_components` at that env state.

Cache: ``<task dir>/dynamics_oracle.h5``, one group ``traj_i`` per episode with ``step`` [F],
``gaussians`` [F, M, 3] and ``components`` [F, M, 6] for the F frames of ``observations.h5``;
attribute ``count``. Written atomically, computed by replaying the recorded env states in a
``state``-mode env (no rendering), and rebuilt only when missing or made with another count.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch
from mani_skill.trajectory.utils import index_dict
from tqdm import tqdm

from physmani_ms.atomic_io import atomic_path
from physmani_ms.data.observations import batched_state
from physmani_ms.experts.runner import make_expert_env
from physmani_ms.policy.dynamics import oracle_components
from physmani_ms.policy.observation import PolicyObservation, from_keyframe

CACHE = "dynamics_oracle.h5"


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
    env = make_expert_env(meta["env_info"]["env_id"])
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


def load_features(task_dir: Path, episode: str, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cached ``(gaussians [M, 3], components [M, 6])`` of one keyframe; a one-line error if the
    cache is corrupt or lacks it."""
    path = Path(task_dir) / CACHE
    try:
        with h5py.File(path, "r") as f:
            group = f[episode]
            frame = int(np.searchsorted(group["step"][:], step))
            if frame >= len(group["step"]) or group["step"][frame] != step:
                raise KeyError(f"step {step}")
            return torch.from_numpy(group["gaussians"][frame]), torch.from_numpy(group["components"][frame])
    except (OSError, KeyError) as err:
        raise ValueError(f"corrupt feature cache {str(path)!r}: no {episode} ({err}); delete it to rebuild") from None

