"""Reading demo datasets: validation (``physmani-ms dataset-info``) and the policy's samples.

A dataset root holds one folder per env id, as written by ``collect.py`` (``trajectory.h5``,
``trajectory.json``, ``split.json``) and ``observations.py`` (``observations.h5``).

A sample (:class:`DemoDataset`) is one rendered frame at step t of one episode (steps as in
``physmani_ms/actions.py``: t steps taken; the loop queries there):
- the frame's observation: ``rgb`` [C, H, W, 3] uint8, ``depth`` [C, H, W] int16 mm,
  ``segmentation`` [C, H, W] int16, ``intrinsic_cv`` [C, 3, 3], ``extrinsic_cv`` [C, 3, 4];
- ``proprio_history`` [history, 8]: TCP pose (p xyz, q wxyz) and finger opening (m) at steps
  t - 2q, t - q and t for the query spacing q (clamped at 0), oldest first, as the closed loop
  gives it (``physmani_ms.actions.proprio_rows``);
- the label, by ``action``:
  - ``chunk``: ``waypoints`` [J, 8], the commanded TCP target (p, wxyz) and gripper command (1
    open, 0 closed) of steps t + 1 ... t + J (``timed_labels.py``), the last step repeating past
    the episode's end;
  - ``keypose``: ``next_keyposes`` [horizon, 8], the keyposes after step t (TCP pose, gripper
    command) and ``keypose_offsets`` [horizon], their steps minus t, the last one repeating;
- ``instruction``, ``env_id``, ``seed``, ``step`` (t), ``target_pose`` [7] (the moving
  target's pose at step t, world frame, p xyz then q wxyz), ``target_id``;
- ``grasp_pose`` [7]: the pose at step t of the body to grasp (the first of the task's
  :data:`~physmani_ms.data.bodies.BODIES`; the moving target's pose where the two are one body);
- what the reference predictors read (:meth:`DemoDataset.labels`, which gives a sample without
  its observation): ``tcp_previous``, ``last_gripper_open``, ``phase`` and ``grasp_sent``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from physmani_ms.actions import ACTIONS, HISTORY, proprio_rows
from physmani_ms.atomic_io import atomic_path, write_text_atomic
from physmani_ms.data.bodies import BODIES, task_name
from physmani_ms.data.observations import DEFAULT_FRAMES
from physmani_ms.data.timed_labels import GROUP as TIMED
from physmani_ms.data.timed_labels import HANDOVER, has_timed_labels, write_timed_labels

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


def fix_task(task_dir: Path) -> list[str]:
    """Bring an older task folder up to date, atomically, file by file; returns what was fixed:
    ``trajectory.json`` rewritten as :func:`convertible_meta` (datasets collected before the
    collection left ``render_backend`` out), and the timed labels (``timed_labels.py``) added from
    the recorded actions and env states to ``trajectory.h5`` and the shards that lack them."""
    task_dir = Path(task_dir)
    path = task_dir / "trajectory.json"
    meta = _read_json(path)
    _check_meta(path, meta)
    fixed = []
    if convertible_meta(meta) != meta:
        write_text_atomic(path, json.dumps(convertible_meta(meta), indent=2))
        fixed.append(f"{path} (env_kwargs without render_backend)")
    stale = [h5 for h5 in [task_dir / "trajectory.h5", *sorted((task_dir / "shards").glob("seed_*.h5"))]
             if h5.exists() and not _all_timed(h5)]
    if stale:
        planner = _planner(meta["env_info"]["env_id"])
        for h5 in stale:
            with atomic_path(h5) as tmp:
                shutil.copyfile(h5, tmp)
                with h5py.File(tmp, "a") as f:
                    for name in f:
                        if not has_timed_labels(f[name]):
                            write_timed_labels(f[name], planner)
            fixed.append(f"{h5} (timed labels from the recorded actions)")
    return fixed


def _all_timed(h5_path: Path) -> bool:
    with _open_h5(h5_path) as f:
        return all(has_timed_labels(f[name]) for name in f)


def _planner(env_id: str):
    """The experts' ``ArmPlanner`` of ``env_id``'s Panda (its kinematics), from a state env."""
    from physmani_ms.experts.planning import ArmPlanner
    from physmani_ms.tasks.envs import make_task_env

    env = make_task_env(env_id)
    try:
        env.reset(seed=0)
        return ArmPlanner(env.unwrapped)
    finally:
        env.close()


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


class DemoDataset:
    """Policy training samples (see the module docstring) of one split, over the task folders
    of ``root`` (one dataset root or several, e.g. the demos and a DAgger collection's), or those
    of ``env_ids``, and of the split's first ``episodes`` episodes per task folder if given: one
    sample per rendered frame of ``observations.h5`` at a step t before the episode's end
    (``keypose``: before its last keypose), and in a DAgger episode not before its handover step
    (``timed_labels.py``). ``action`` (``chunk`` or ``keypose``)
    chooses the label, ``horizon`` its length (J waypoints, or keyposes), and ``query_every`` q
    the spacing of the proprioception history (t - (history - 1) q ... t)."""

    def __init__(self, root: Path | Sequence[Path], split: str = "train", env_ids: list[str] | None = None,
                 action: str = "keypose", horizon: int = 1, query_every: int = 10, history: int = HISTORY,
                 episodes: int | None = None):
        if split not in SPLITS:
            raise ValueError(f"invalid split {split!r}; allowed: {', '.join(SPLITS)}")
        if action not in ACTIONS:
            raise ValueError(f"invalid action {action!r}; allowed: {', '.join(ACTIONS)}")
        self.action, self.horizon, self.query_every, self.history = action, horizon, query_every, history
        self.samples: list[tuple[Path, str, int]] = []  # (task folder, episode group, step t)
        roots = [root] if isinstance(root, (str, Path)) else list(root)
        dirs = [d for r in roots for d in task_dirs(r)]
        if env_ids:
            known = {d.name for d in dirs}
            missing = [e for e in env_ids if e not in known]
            if missing:
                where = " or ".join(repr(str(r)) for r in roots)
                raise ValueError(f"no data for {missing[0]!r} under {where}; present: {', '.join(sorted(known))}")
            dirs = [d for d in dirs if d.name in env_ids]
        for task_dir in dirs:
            split_ids = _read_json(task_dir / "split.json")[split]["episode_ids"][:episodes]
            obs_path = task_dir / "observations.h5"
            if not obs_path.exists():
                raise ValueError(f"no observations.h5 in {str(task_dir)!r}; collect with --observations {DEFAULT_FRAMES}")
            with _open_h5(task_dir / "trajectory.h5") as trajs, _open_h5(obs_path) as obs:
                for i in split_ids:
                    traj = trajs[f"traj_{i}"]
                    if not has_timed_labels(traj):
                        raise ValueError(f"{str(task_dir / 'trajectory.h5')!r} has no timed labels; "
                                         f"`physmani-ms dataset-info --fix {task_dir.parent}` adds them")
                    first = int(traj.attrs.get(HANDOVER, 0))
                    end = traj["keyposes/step"][-1] if action == "keypose" else len(traj["actions"])
                    self.samples += [(task_dir, f"traj_{i}", int(t)) for t in obs[f"traj_{i}/step"][:] if first <= t < end]

    def __len__(self) -> int:
        return len(self.samples)

    def labels(self, index: int) -> dict:
        """Sample ``index`` without its observation: ``proprio_history``, the label, ``env_id``,
        ``step``, and what the reference predictors read (``policy/references.py``):
        ``tcp_previous`` [8] (the proprioception after step t - 1; at t = 0 that of step 0),
        ``last_gripper_open`` (the gripper command of step t; True at t = 0, the open start),
        ``phase`` (keyposes reached by step t) and ``grasp_sent`` (a close command sent by step t);
        ``grasp_pose`` where the task's body to grasp is not its moving target (else
        :meth:`__getitem__` gives it the ``target_pose``)."""
        task_dir, name, t = self.samples[index]
        with h5py.File(task_dir / "trajectory.h5", "r") as f:
            traj = f[name]
            timed = traj[TIMED]
            proprio_all = timed["proprio"][:]
            gripper_open = timed["gripper_open"][:]
            proprio = proprio_all[proprio_rows(t, self.query_every, self.history)]
            steps = traj["keyposes"]["step"][:]
            grasp = _grasp_pose(traj, task_dir, name, t)
            if self.action == "chunk":
                rows = np.minimum(np.arange(t, t + self.horizon), len(gripper_open) - 1)
                label = dict(waypoints=np.concatenate(
                    [timed["waypoints"][:][rows], gripper_open[rows, None].astype(np.float32)], axis=1))
            else:
                kp = traj["keyposes"]
                ahead = np.minimum(np.searchsorted(steps, t, side="right") + np.arange(self.horizon), len(steps) - 1)
                label = dict(next_keyposes=np.concatenate(
                    [kp["tcp_pose"][:][ahead], kp["gripper_open"][:][ahead, None].astype(np.float32)], axis=1),
                    keypose_offsets=(steps[ahead] - t).astype(np.int64))
        label.update({} if grasp is None else dict(grasp_pose=grasp))
        return dict(label, proprio_history=proprio.astype(np.float32), env_id=task_dir.name, step=t,
                    tcp_previous=proprio_all[max(t - 1, 0)].astype(np.float32),
                    last_gripper_open=bool(gripper_open[t - 1]) if t > 0 else True,
                    phase=int(np.searchsorted(steps, t, side="right")), grasp_sent=bool(np.any(~gripper_open[:t])))

    def __getitem__(self, index: int) -> dict:
        task_dir, name, t = self.samples[index]
        sample = self.labels(index)
        with h5py.File(task_dir / "observations.h5", "r") as f:
            obs = f[name]
            frame = int(np.searchsorted(obs["step"][:], t))
            sample.update({k: obs[k][frame] for k in OBS_KEYS})
            sample["target_pose"] = obs["target_pose"][frame]
            sample.update(instruction=str(obs.attrs["instruction"]), seed=int(obs.attrs["seed"]),
                          target_id=int(obs.attrs["target_id"]))
        sample.setdefault("grasp_pose", sample["target_pose"])  # the task grasps its moving target
        return sample


def _grasp_pose(traj: h5py.Group, task_dir: Path, name: str, t: int) -> np.ndarray | None:
    """The pose [7] at step ``t`` of the task's body to grasp, from episode ``traj``'s recorded
    ``env_states/actors/<body>``; None where the task grasps its moving target (``target_pose``)."""
    before, after = BODIES[task_name(task_dir.name)]
    if before == after:
        return None
    actors = traj["env_states/actors"]
    if before not in actors:
        raise ValueError(f"{str(task_dir / 'trajectory.h5')!r} {name} records no actor {before!r}, the body to "
                         f"grasp; recorded: {sorted(actors)}")
    return actors[before][t, :7].astype(np.float32)
