"""DAgger data (Ross et al., 2011): the policy acts for the first steps of an episode, then the
scripted expert takes over from the state the policy left, and the expert's part is the label.

The trained policy closes in on states the demos never visit (``docs/policy.md``, "Why
validation does not carry into the loop"); here the expert shows what to do from them. The
experts plan from any arm pose (spread starts, ``collect.py``'s ``start_noise``) and read the
moving fixture's state at the sim clock, so they take over mid-episode.

Per seed of the base dataset's train split (so that no val or test scene is trained on):
- a handover step h is drawn uniformly from ``handover`` (inclusive) by a generator seeded with
  (:data:`HANDOVER_SEED`, seed), so a resumed collection draws the same;
- the policy runs in the closed loop (``eval/closed_loop.py``, zero latency, its own query
  spacing and fixed noise) for h steps, then the expert acts from that state under the same
  ``RecordEpisode`` (``collect.py``'s ``record_episode`` with a prefix). An episode is kept only
  if the expert then succeeds; one the policy solves before h is not kept (no expert label).

Layout of ``OUT/<env_id>/``: ``collect.py``'s (shards, ``attempts.json``, ``trajectory.{h5,json}``,
``observations.h5``), with every episode's handover step (``timed_labels.HANDOVER``) on its
``traj_i`` group and JSON episode, keyposes at steps counted from the reset, a ``split.json``
that puts every episode in ``train``, and ``dagger.json``: the policy, base dataset and handover
range, which a resumed collection must match. ``physmani-ms train --extra-data OUT`` adds its
samples (steps t >= h only: ``DemoDataset``) to the demos' train split.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.data.collect import (TRAJECTORY, committed_seeds, env_kwargs, load_attempts, merge_shards,
                                      merged_seeds, record_episode, save_attempts)
from physmani_ms.data.observations import DEFAULT_FRAMES, observations_done, parse_frames, replay_observations
from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import CheckpointPolicy, TimedPolicy
from physmani_ms.policy.checkpoint import load_checkpoint
from physmani_ms.tasks.envs import make_task_env

HANDOVER_SEED = 2011
"""Seeds the per-seed draw of the handover step, with the episode's seed."""


def handover_step(seed: int, low: int, high: int) -> int:
    """The step at which the expert takes over on ``seed``: uniform on ``low`` ... ``high``."""
    return int(np.random.default_rng([HANDOVER_SEED, seed]).integers(low, high + 1))


def parse_handover(spec: str) -> tuple[int, int]:
    """``"A-B"`` -> (A, B), steps with 1 <= A <= B."""
    lo, _, hi = spec.partition("-")
    try:
        low, high = int(lo), int(hi or lo)
    except ValueError:
        low = high = 0
    if not 1 <= low <= high:
        raise ValueError(f"invalid handover {spec!r}; allowed: 'A-B', steps with 1 <= A <= B")
    return low, high


def all_train(seeds: list[int]) -> dict[str, list[int]]:
    """A DAgger folder's split: every seed trains (its seeds are the base dataset's train seeds)."""
    return dict(train=sorted(seeds), val=[], test=[])


def _base(data: Path, env_id: str) -> tuple[list[int], float | None]:
    """The base dataset's train seeds for ``env_id`` and its start noise (None: the task's)."""
    task_dir = Path(data) / env_id
    if not (task_dir / "split.json").exists():
        raise ValueError(f"no collected {env_id!r} under {str(data)!r}; collect it first (physmani-ms collect)")
    meta = json.loads((task_dir / f"{TRAJECTORY}.json").read_text())
    split = json.loads((task_dir / "split.json").read_text())
    return split["train"]["seeds"], meta["env_info"]["env_kwargs"].get("robot_init_qpos_noise")


def policy_prefix(policy: TimedPolicy, query_every: int, env_id: str, start_noise: float | None,
                  low: int, high: int) -> Callable:
    """``record_episode``'s prefix: ``policy``'s closed loop (queried every ``query_every``
    steps, rendered through an observer env if it reads more than the state) for the seed's
    handover steps; None where it solved the task before them."""

    def prefix(recorder, seed: int) -> int | None:
        rendered = policy.obs_mode != "state"
        observer = make_task_env(env_id, obs_mode=policy.obs_mode, **env_kwargs(start_noise)) if rendered else None
        try:
            record, = run_closed_loop(recorder, policy, env_id, [seed], query_every, Latency.parse("0"),
                                      observer, stop_at=handover_step(seed, low, high))
        finally:
            if observer is not None:
                observer.close()
        return None if record["success"] else record["steps"]

    return prefix


def collect_dagger(env_id: str, policy_path: Path, data: Path, out: Path, handover: str = "10-40",
                   episodes: int | None = None, observations: str | None = DEFAULT_FRAMES,
                   progress: bool = True) -> Path:
    """DAgger episodes of ``env_id`` (see the module docstring) for the first ``episodes`` train
    seeds of the dataset root ``data`` (default all), by the checkpoint ``policy_path``, into
    ``out/<env_id>/``, resuming what an earlier run of the same folder left; then render their
    ``observations`` frames. Returns the task folder."""
    low, high = parse_handover(handover)
    observations = None if observations is None else parse_frames(observations)
    seeds, start_noise = _base(data, env_id)
    seeds = seeds[:episodes]
    trained = load_checkpoint(policy_path)["config"]  # the checkpoint's own protocol
    policy = CheckpointPolicy(str(policy_path), env_id, trained["action"], trained["horizon"],
                              query_every=trained["query_every"])
    task_dir = Path(out) / env_id
    settings = dict(policy=str(policy_path), data=str(data), handover=[low, high])
    if (task_dir / "dagger.json").exists() and (saved := json.loads((task_dir / "dagger.json").read_text())) != settings:
        changed = next(k for k in settings if saved.get(k) != settings[k])
        raise ValueError(f"{str(task_dir)!r} was collected with another {changed} ({saved.get(changed)!r}); "
                         "collect with the same settings or into another --out")
    task_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(task_dir / "dagger.json", json.dumps(settings, indent=2))
    attempts = load_attempts(task_dir)
    prefix = policy_prefix(policy, trained["query_every"], env_id, start_noise, low, high)
    for seed in tqdm([s for s in seeds if s not in attempts], desc=f"DAgger {env_id}", disable=not progress):
        attempts[seed] = record_episode(env_id, seed, task_dir, start_noise, prefix)
        save_attempts(task_dir, attempts)
    kept = [s for s in committed_seeds(task_dir) if s in seeds]
    if not kept:
        raise ValueError(f"the expert took over no episode of {env_id} successfully; see {str(task_dir / 'attempts.json')!r}")
    if merged_seeds(task_dir) != kept:
        merge_shards(task_dir, kept, all_train)
    if observations is not None and not observations_done(task_dir, observations, len(kept)):
        replay_observations(task_dir, observations, progress=progress)
    return task_dir
