"""Reading demo datasets: validation (``physmani-ms dataset-info``) and the policy's samples.

A dataset root holds one folder per env id, as written by ``collect.py`` (``trajectory.h5``,
``trajectory.json``, ``split.json``) and ``observations.py`` (``observations.h5``).

A sample (:class:`KeyposeDataset`) is one keyframe of one episode:
- the frame's observation: ``rgb`` [C, H, W, 3] uint8, ``depth`` [C, H, W] int16 mm,
  ``segmentation`` [C, H, W] int16, ``intrinsic_cv`` [C, 3, 3], ``extrinsic_cv`` [C, 3, 4];
- ``proprio_history`` [history, 8]: TCP pose (p xyz, q wxyz) and finger opening (m, the sum of
  the two finger joints) at this keyframe and the ones before it, oldest first (the first
  keyframe repeats where the episode is shorter);
- ``next_keyposes`` [horizon, 8]: the next keyposes' TCP pose and gripper command (1 open,
  0 closed), the last one repeating past the episode's end;
- ``instruction``, ``env_id``, ``seed``, ``step``, ``target_pose`` [7], ``target_id``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from physmani_ms.atomic_io import write_text_atomic

SPLITS = ("train", "val", "test")
OBS_KEYS = ("rgb", "depth", "segmentation", "intrinsic_cv", "extrinsic_cv")
COLLECTION_ONLY_KWARGS = ("render_backend",)
"""Env kwargs that collection uses for speed (``render_backend="none"`` in ``state`` mode) and
that ``trajectory.json`` must not record: ManiSkill's ``replay_trajectory`` rebuilds its env from
the recorded ``env_kwargs`` plus the requested obs mode, and no renderer means no rgb, depth or
point-cloud observations."""


def task_dirs(root: Path) -> list[Path]:
    """The task folders under ``root`` (those with a ``trajectory.json``), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"dataset folder {str(root)!r} does not exist")
    dirs = sorted(p.parent for p in root.glob("*/trajectory.json"))
    if not dirs:
        raise ValueError(f"no task folders (*/trajectory.json) under {str(root)!r}")
    return dirs


def _corrupt(path: Path, why: str) -> ValueError:
    return ValueError(f"corrupt dataset file {str(path)!r}: {why}")


def _read_json(path: Path) -> dict:
    if not path.exists():
        raise _corrupt(path, "missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise _corrupt(path, f"not valid JSON ({err.msg if hasattr(err, 'msg') else err})") from None


def _open_h5(path: Path) -> h5py.File:
    if not path.exists():
        raise _corrupt(path, "missing")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise _corrupt(path, f"not a readable HDF5 file ({str(err).splitlines()[0]})") from None


def convertible_meta(meta: dict) -> dict:
    """``trajectory.json``'s contents with :data:`COLLECTION_ONLY_KWARGS` left out of
    ``env_info.env_kwargs``: the env kwargs a user needs to rebuild the env in any obs mode."""
    env_info = meta["env_info"]
    kwargs = {k: v for k, v in env_info["env_kwargs"].items() if k not in COLLECTION_ONLY_KWARGS}
    return dict(meta, env_info=dict(env_info, env_kwargs=kwargs))


def fix_task(task_dir: Path) -> bool:
    """Rewrite ``trajectory.json`` of ``task_dir`` (atomically) as :func:`convertible_meta`, if it
    is not already; returns whether it was rewritten. (Datasets collected before the collection
    left ``render_backend`` out.)"""
    path = Path(task_dir) / "trajectory.json"
    meta = _read_json(path)
    _check_meta(path, meta)
    fixed = convertible_meta(meta)
    if fixed == meta:
        return False
    write_text_atomic(path, json.dumps(fixed, indent=2))
    return True


def _check_meta(meta_path: Path, meta: dict) -> None:
    """``trajectory.json`` has ``env_info.env_id``, an ``env_info.env_kwargs`` dict and episodes."""
    env_info = meta.get("env_info") if isinstance(meta, dict) else None
    if not (isinstance(env_info, dict) and env_info.get("env_id") and isinstance(env_info.get("env_kwargs"), dict)
            and isinstance(meta.get("episodes"), list)):
        raise _corrupt(meta_path, "no env_info.env_id, env_info.env_kwargs or episodes")


@dataclass
class TaskSummary:
    env_id: str
    episodes: int
    splits: dict[str, int]
    keyposes: int
    observation_frames: int  # 0 without observations.h5
    bytes_on_disk: int


def validate_task(task_dir: Path) -> TaskSummary:
    """Check one task folder's files against each other; a one-line ValueError naming the file
    at the first problem."""
    task_dir = Path(task_dir)
    meta_path, h5_path = task_dir / "trajectory.json", task_dir / "trajectory.h5"
    meta = _read_json(meta_path)
    _check_meta(meta_path, meta)
    env_id, episodes, env_kwargs = meta["env_info"]["env_id"], meta["episodes"], meta["env_info"]["env_kwargs"]
    stale = [k for k in COLLECTION_ONLY_KWARGS if k in env_kwargs]
    if stale:
        raise ValueError(f"{str(meta_path)!r} records env_kwargs {stale[0]}={env_kwargs[stale[0]]!r}, with which "
                         f"ManiSkill's replay_trajectory cannot render observations; "
                         f"`physmani-ms dataset-info --fix {task_dir.parent}` removes it")
    keyposes = _check_trajectories(h5_path, episodes)
    split = _check_split(task_dir / "split.json", episodes)
    obs_path = task_dir / "observations.h5"
    frames = _check_observations(obs_path, episodes) if obs_path.exists() else 0
    size = sum(p.stat().st_size for p in task_dir.iterdir() if p.is_file())
    return TaskSummary(env_id, len(episodes), {name: len(split[name]["seeds"]) for name in SPLITS},
                       keyposes, frames, size)


def _read_episodes(path: Path, episodes: list[dict], read) -> list[tuple[dict, str, object]]:
    """``(episode, group name, read(group))`` for each episode's group of the HDF5 file at
    ``path``, in order; a missing group or dataset is a one-line error naming the file."""
    out = []
    with _open_h5(path) as f:
        for ep in episodes:
            name = f"traj_{ep['episode_id']}"
            try:
                out.append((ep, name, read(f[name])))
            except (KeyError, OSError, StopIteration) as err:
                raise _corrupt(path, f"episode {name} is incomplete ({err})") from None
    return out


def _check_trajectories(h5_path: Path, episodes: list[dict]) -> int:
    """Each episode's group is complete and matches its JSON entry; returns the keypose count."""
    def read(traj):
        actors = traj["env_states/actors"]
        return (traj["actions"].shape[0], actors[next(iter(actors))].shape[0], traj["keyposes/step"][:],
                bool(traj["success"][-1]))

    keyposes = 0
    for ep, name, (actions, states, steps, success) in _read_episodes(h5_path, episodes, read):
        if actions != ep["elapsed_steps"] or states != actions + 1:
            raise _corrupt(h5_path, f"episode {name} has {actions} actions and {states} states, "
                                    f"expected {ep['elapsed_steps']} and {ep['elapsed_steps'] + 1}")
        if len(steps) == 0 or steps.max() > actions or not success:
            raise _corrupt(h5_path, f"episode {name} has keyposes past its end, none, or no final success")
        keyposes += len(steps)
    return keyposes


def _check_split(split_path: Path, episodes: list[dict]) -> dict:
    """The split's seeds partition the episodes' seeds; returns the split."""
    split = _read_json(split_path)
    seeds = sorted(ep["episode_seed"] for ep in episodes)
    try:
        split_seeds = sorted(s for name in SPLITS for s in split[name]["seeds"])
    except (KeyError, TypeError):
        raise _corrupt(split_path, f"needs {', '.join(SPLITS)} with seeds") from None
    if split_seeds != seeds:
        raise _corrupt(split_path, "its seeds are not a partition of the episodes' seeds")
    return split


def _check_observations(obs_path: Path, episodes: list[dict]) -> int:
    """Every episode has a group whose arrays agree on the frame count; returns the frames."""
    def read(group):
        n = group["step"].shape[0]
        return n, [k for k in OBS_KEYS if group[k].shape[0] != n]

    frames = 0
    for _, name, (n, bad) in _read_episodes(obs_path, episodes, read):
        if bad:
            raise _corrupt(obs_path, f"episode {name}: {', '.join(bad)} do not have {n} frames")
        frames += n
    return frames


def summary_table(rows: list[TaskSummary]) -> str:
    lines = ["| env id | episodes | train | val | test | keyposes | obs frames | MB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.env_id} | {r.episodes} | {r.splits['train']} | {r.splits['val']} | "
                     f"{r.splits['test']} | {r.keyposes} | {r.observation_frames} | {r.bytes_on_disk / 1e6:.1f} |")
    return "\n".join(lines)


class KeyposeDataset:
    """Policy training samples (see the module docstring) of one split, over the task folders
    of ``root`` (or those of ``env_ids``), and of the split's first ``episodes`` episodes per task
    if given. Needs ``observations.h5`` with keypose frames."""

    def __init__(self, root: Path, split: str = "train", env_ids: list[str] | None = None,
                 history: int = 3, horizon: int = 1, episodes: int | None = None):
        if split not in SPLITS:
            raise ValueError(f"invalid split {split!r}; allowed: {', '.join(SPLITS)}")
        self.history, self.horizon = history, horizon
        self.samples: list[tuple[Path, str, int]] = []
        dirs = task_dirs(root)
        if env_ids:
            known = {d.name for d in dirs}
            missing = [e for e in env_ids if e not in known]
            if missing:
                raise ValueError(f"no data for {missing[0]!r} under {str(root)!r}; present: {', '.join(sorted(known))}")
            dirs = [d for d in dirs if d.name in env_ids]
        for task_dir in dirs:
            split_ids = _read_json(task_dir / "split.json")[split]["episode_ids"][:episodes]
            obs_path = task_dir / "observations.h5"
            if not obs_path.exists():
                raise ValueError(f"no observations.h5 in {str(task_dir)!r}; collect with --observations keyposes")
            with _open_h5(task_dir / "trajectory.h5") as f:
                counts = {i: len(f[f"traj_{i}/keyposes/step"]) for i in split_ids}
            for i in split_ids:
                self.samples += [(task_dir, f"traj_{i}", j) for j in range(counts[i])]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        task_dir, name, j = self.samples[index]
        with h5py.File(task_dir / "trajectory.h5", "r") as f:
            kp = f[name]["keyposes"]
            poses, opens = kp["tcp_pose"][:], kp["gripper_open"][:].astype(np.float32)
            steps = kp["step"][:]
        with h5py.File(task_dir / "observations.h5", "r") as f:
            obs = f[name]
            frame_steps = obs["step"][:]

            def frame_of(i: int) -> int:
                """Sample i's frame: the reset for i <= 0, else where keypose i - 1 was reached."""
                return int(np.searchsorted(frame_steps, 0 if i <= 0 else steps[i - 1]))

            frame = frame_of(j)
            sample = {k: obs[k][frame] for k in OBS_KEYS}
            past = [frame_of(i) for i in range(j - self.history + 1, j + 1)]
            tcp, qpos = obs["tcp_pose"][:], obs["qpos"][:]
            sample["proprio_history"] = np.concatenate(
                [tcp[past], (qpos[past, 7] + qpos[past, 8])[:, None]], axis=1).astype(np.float32)
            sample["target_pose"] = obs["target_pose"][frame]
            sample.update(instruction=str(obs.attrs["instruction"]), seed=int(obs.attrs["seed"]),
                          target_id=int(obs.attrs["target_id"]), step=int(frame_steps[frame]))
        ahead = np.minimum(np.arange(j, j + self.horizon), len(steps) - 1)
        sample["next_keyposes"] = np.concatenate([poses[ahead], opens[ahead, None]], axis=1)
        sample["env_id"] = task_dir.name
        return sample
