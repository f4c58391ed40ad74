"""Demo collection: run an expert in ``state`` mode over consecutive seeds until it has N
successes, and write ManiSkill's own trajectory files with keyposes and a split manifest.

Layout of ``OUT/<env_id>/``
- ``shards/seed_XXXXXX.{h5,json}``: one successful episode each, written by ManiSkill's
  ``RecordEpisode`` (env states, actions, rewards, success) plus ``keyposes/{step, tcp_pose,
  gripper_open}`` and the timed labels ``timed/{waypoints, gripper_open, proprio}``
  (``timed_labels.py``: the commanded TCP target and gripper command of every step) in its
  ``traj_0`` group, and ``instruction``/``keyposes`` in its JSON episode.
  A shard is written in a temporary folder and moved in, the ``.json`` last: a shard counts only
  once its ``.json`` exists, so an interrupted episode leaves nothing behind.
- ``attempts.json``: every seed tried, with success, steps, wall time and failure (atomic).
- ``trajectory.{h5,json}``: the shards merged in seed order (``traj_0`` ... ``traj_{N-1}``),
  rebuilt atomically from the shards at the end of every run, so that an interrupted and resumed
  collection writes the same file as an uninterrupted one. Its ``env_kwargs`` leave out the
  collection's ``render_backend="none"`` (:func:`~physmani_ms.data.dataset.convertible_meta`), so
  ``python -m mani_skill.trajectory.replay_trajectory --traj-path .../trajectory.h5
  --use-env-states`` replays it and ``-o pointcloud`` / ``-c pd_ee_delta_pose`` convert it.
- ``split.json``: train/val/test seeds, 100/20/40 of 160 (the same proportions for other N), a
  deterministic function of the successful seeds (:func:`split_seeds`).

``start_noise`` (rad) sets the tasks' ``robot_init_qpos_noise``, the standard deviation of the
arm's start joints about the rest pose (the tasks' default: 0.02, ManiSkill's), so that the
demos start from arm poses spread over the workspace; the rest of a seed's scene is drawn as
without it. It is in the files' ``env_kwargs``, and a folder is resumed only with its own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
from mani_skill.utils.logging_utils import logger as maniskill_logger
from mani_skill.utils.wrappers.record import RecordEpisode
from tqdm import tqdm

from physmani_ms.atomic_io import atomic_path, write_text_atomic
from physmani_ms.data.dataset import convertible_meta
from physmani_ms.data.instructions import instruction_for
from physmani_ms.data.observations import DEFAULT_FRAMES, observations_done, parse_frames, replay_observations
from physmani_ms.data.timed_labels import HANDOVER, write_timed_labels
from physmani_ms.experts import Keypose, expert_for
from physmani_ms.experts.planning import ArmPlanner
from physmani_ms.tasks.envs import make_task_env
from physmani_ms.tasks.base import ALL_ENV_IDS, ROBOT_INIT_QPOS_NOISE, check_env_ids

GIT_WARNING = "mani_skill is not installed with git."
"""What ManiSkill's ``RecordEpisode`` logs at every recording of a pip-installed ManiSkill."""


class _FirstOnly(logging.Filter):
    """Lets :data:`GIT_WARNING` through once per process, not once per demo."""

    seen = False

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() != GIT_WARNING:
            return True
        first, _FirstOnly.seen = not _FirstOnly.seen, True
        return first


maniskill_logger.addFilter(_FirstOnly())

SPLIT_FRACTIONS = {"train": 100 / 160, "val": 20 / 160, "test": 40 / 160}
SPLIT_SEED = 0
TRAJECTORY = "trajectory"


def split_seeds(seeds: list[int]) -> dict[str, list[int]]:
    """Train/val/test seeds: the sorted seeds shuffled by a fixed RNG, then cut by
    ``SPLIT_FRACTIONS`` (100/20/40 for 160). Each split is returned sorted."""
    order = np.random.default_rng(SPLIT_SEED).permutation(sorted(seeds))
    n_train = round(SPLIT_FRACTIONS["train"] * len(order))
    n_val = round(SPLIT_FRACTIONS["val"] * len(order))
    cuts = {"train": order[:n_train], "val": order[n_train:n_train + n_val], "test": order[n_train + n_val:]}
    return {name: sorted(int(s) for s in part) for name, part in cuts.items()}


def shard_path(task_dir: Path, seed: int) -> Path:
    return task_dir / "shards" / f"seed_{seed:06d}.h5"


def committed_seeds(task_dir: Path) -> list[int]:
    """Seeds whose shard is complete (its ``.json`` exists)."""
    return sorted(int(p.stem.removeprefix("seed_")) for p in (task_dir / "shards").glob("seed_*.json"))


def load_attempts(task_dir: Path) -> dict[int, dict]:
    path = task_dir / "attempts.json"
    if not path.exists():
        return {}
    return {int(seed): record for seed, record in json.loads(path.read_text()).items()}


def save_attempts(task_dir: Path, attempts: dict[int, dict]) -> None:
    write_text_atomic(task_dir / "attempts.json", json.dumps({str(s): a for s, a in sorted(attempts.items())}, indent=2))


def env_kwargs(start_noise: float | None) -> dict:
    """The collection env's kwargs for ``start_noise`` (None: the task's default)."""
    return {} if start_noise is None else dict(robot_init_qpos_noise=float(start_noise))


def _check_start_noise(task_dir: Path, start_noise: float | None) -> None:
    """Refuse, in one line, to add to a folder collected with another start noise."""
    committed = committed_seeds(task_dir)
    if not committed:
        return
    saved = json.loads(shard_path(task_dir, committed[0]).with_suffix(".json").read_text())["env_info"]["env_kwargs"]
    before = saved.get("robot_init_qpos_noise", ROBOT_INIT_QPOS_NOISE)
    asked = ROBOT_INIT_QPOS_NOISE if start_noise is None else start_noise
    if before != asked:
        raise ValueError(f"{str(task_dir)!r} was collected with start noise {before} rad, not {asked}; "
                         "collect with the same --start-noise or into another --out")


def record_episode(env_id: str, seed: int, task_dir: Path, start_noise: float | None = None,
                   prefix: Callable[[RecordEpisode, int], int | None] | None = None) -> dict:
    """Run the expert on ``seed`` in a fresh env under a ``RecordEpisode`` (a fresh env, so that
    an episode does not depend on the ones before it: a resumed collection reproduces it); commit
    a shard if it succeeds. Returns the attempt record ``{success, steps, wall_s, failure}``.

    ``prefix(recorder, seed)`` (DAgger, ``dagger.py``) resets the recorder with the seed, acts for
    the first steps itself and returns how many it took, h: the expert takes over from the state
    it leaves, its keyposes' steps count from the reset, and the shard's ``traj_0`` gets the
    attribute ``handover_step`` h (the JSON episode too); where it returns None (it solved the
    task itself) nothing is committed. Without it the expert acts from the reset."""
    shards = task_dir / "shards"
    shards.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=shards, prefix=".tmp-") as tmp:
        recorder = RecordEpisode(make_task_env(env_id, **env_kwargs(start_noise)), tmp, trajectory_name="episode", save_video=False,
                                 save_on_reset=False, record_env_state=True, source_type="motionplanning",
                                 source_desc=("physmani-ms privileged scripted expert" if prefix is None else
                                              "a policy's first steps, then physmani-ms's privileged scripted expert"))
        if prefix is None:
            recorder.reset(seed=seed)
            handover = None
        else:
            handover = prefix(recorder, seed)
            if handover is None:
                recorder.close()
                return dict(success=False, steps=None, wall_s=round(time.perf_counter() - start, 3),
                            failure="the policy solved the task before the handover")
        expert = expert_for(env_id)(recorder)
        outcome = expert.run()
        if outcome.success:
            recorder.flush_trajectory()
        recorder.close()  # closes the env too
        if outcome.success:
            h5, js = Path(tmp) / "episode.h5", Path(tmp) / "episode.json"
            keyposes = [dataclasses.replace(k, step=k.step + (handover or 0)) for k in outcome.keyposes]
            _add_labels(h5, js, keyposes, instruction_for(env_id, seed), expert.arm, handover)
            target = shard_path(task_dir, seed)
            h5.replace(target)
            js.replace(target.with_suffix(".json"))  # the commit
    return dict(success=outcome.success, steps=(handover or 0) + outcome.steps,
                wall_s=round(time.perf_counter() - start, 3), failure=outcome.failure)


def _add_labels(h5_path: Path, json_path: Path, keyposes: list[Keypose], instruction: str,
                planner: ArmPlanner, handover: int | None = None) -> None:
    """The keyposes, the timed labels (``timed_labels.py``), the instruction and, for a DAgger
    episode, the handover step of a shard."""
    with h5py.File(h5_path, "a") as f:
        write_timed_labels(f["traj_0"], planner)
        group = f["traj_0"].create_group("keyposes")
        group.create_dataset("step", data=np.array([k.step for k in keyposes], dtype=np.int32))
        group.create_dataset("tcp_pose", data=np.array([k.tcp_pose for k in keyposes], dtype=np.float32).reshape(-1, 7))
        group.create_dataset("gripper_open", data=np.array([k.gripper_open for k in keyposes], dtype=bool))
        if handover is not None:
            f["traj_0"].attrs[HANDOVER] = handover
    meta = json.loads(json_path.read_text())
    meta["episodes"][0].update(instruction=instruction, num_keyposes=len(keyposes),
                               **({HANDOVER: handover} if handover is not None else {}))
    json_path.write_text(json.dumps(meta, indent=2))


def merged_seeds(task_dir: Path) -> list[int] | None:
    """The seeds in ``trajectory.json``, in order, or ``None`` if there is none yet."""
    path = task_dir / f"{TRAJECTORY}.json"
    if not path.exists() or not (task_dir / f"{TRAJECTORY}.h5").exists():
        return None
    return [ep["episode_seed"] for ep in json.loads(path.read_text())["episodes"]]


def merge_shards(task_dir: Path, seeds: list[int],
                 splits: Callable[[list[int]], dict[str, list[int]]] = split_seeds) -> None:
    """Write ``trajectory.{h5,json}`` from the shards of ``seeds`` (in that order), atomically,
    the ``.json`` last; and ``split.json``, the seeds cut by ``splits``."""
    episodes, meta = [], None
    with atomic_path(task_dir / f"{TRAJECTORY}.h5") as tmp:
        with h5py.File(tmp, "w") as out:
            for episode_id, seed in enumerate(seeds):
                path = shard_path(task_dir, seed)
                with h5py.File(path, "r") as shard:
                    shard.copy(shard["traj_0"], out, name=f"traj_{episode_id}")
                shard_meta = json.loads(path.with_suffix(".json").read_text())
                meta = meta or shard_meta
                episodes.append(dict(shard_meta["episodes"][0], episode_id=episode_id))
    meta = dict(convertible_meta(meta), episodes=episodes)
    meta.pop("commit_info", None)  # a property of the checkout, not of the data
    write_text_atomic(task_dir / f"{TRAJECTORY}.json", json.dumps(meta, indent=2))
    split = splits(seeds)
    episode_of = {seed: i for i, seed in enumerate(seeds)}
    manifest = {name: dict(seeds=part, episode_ids=[episode_of[s] for s in part]) for name, part in split.items()}
    write_text_atomic(task_dir / "split.json", json.dumps(manifest, indent=2))


def collect(env_id: str, num_success: int, out: Path, observations: str | None = DEFAULT_FRAMES,
            progress: bool = True, first_seed: int = 0, max_attempts: int | None = None,
            start_noise: float | None = None) -> Path:
    """Collect ``num_success`` successful demos of ``env_id`` into ``out/<env_id>/`` from
    seed ``first_seed`` on, resuming whatever an earlier run of the same folder left, then
    render their ``observations`` frames (``observations.py``: "every:K", "all", "keyposes" or
    None); returns the task folder. ``start_noise``: see the module docstring.
    Gives up (ValueError) after ``max_attempts`` seeds (default 3 N)."""
    expert_for(env_id)
    if num_success < 1:
        raise ValueError(f"invalid num_success {num_success}; allowed: an int >= 1")
    if start_noise is not None and not start_noise >= 0:
        raise ValueError(f"invalid start noise {start_noise}; allowed: a float >= 0 (rad)")
    if observations is not None:
        observations = parse_frames(observations)
    max_attempts = 3 * num_success if max_attempts is None else max_attempts
    task_dir = Path(out) / env_id
    _check_start_noise(task_dir, start_noise)
    attempts = load_attempts(task_dir)
    for seed in committed_seeds(task_dir):  # committed, but the process died before attempts.json
        attempts.setdefault(seed, dict(success=True, steps=None, wall_s=None, failure=""))
    seed = max(attempts, default=first_seed - 1) + 1
    successes = [s for s, a in sorted(attempts.items()) if a["success"]]
    bar = tqdm(total=num_success, initial=min(len(successes), num_success), desc=env_id, disable=not progress)
    try:
        while len(successes) < num_success:
            if len(attempts) >= max_attempts:
                raise ValueError(f"expert of {env_id} reached only {len(successes)}/{num_success} successes "
                                 f"in {len(attempts)} seeds; raise max_attempts or fix the expert")
            attempts[seed] = record_episode(env_id, seed, task_dir, start_noise)
            save_attempts(task_dir, attempts)
            if attempts[seed]["success"]:
                successes.append(seed)
                bar.update(1)
            seed += 1
    finally:
        bar.close()
    seeds = successes[:num_success]
    if merged_seeds(task_dir) != seeds:
        merge_shards(task_dir, seeds)
    if observations is not None and not observations_done(task_dir, observations, len(seeds)):
        replay_observations(task_dir, observations, progress=progress)
    return task_dir


def collect_all(num_success: int, out: Path, observations: str | None = DEFAULT_FRAMES,
                env_ids: list[str] | None = None, start_noise: float | None = None) -> list[Path]:
    """:func:`collect` for every task (or ``env_ids``), with overall progress."""
    env_ids = ALL_ENV_IDS if not env_ids else env_ids
    check_env_ids(env_ids)
    return [collect(env_id, num_success, out, observations, start_noise=start_noise)
            for env_id in tqdm(env_ids, desc="tasks")]
