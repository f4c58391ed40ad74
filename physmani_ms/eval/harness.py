"""``physmani-ms eval``: closed-loop evaluation of a policy over (task, seed) episodes.

- **Jobs** are the (env id, seed) pairs of ``env_ids`` x ``seeds``, in that order; ``shard
  i/n`` keeps every n-th from the i-th, so n machines split the work deterministically and
  ``physmani-ms eval-merge`` joins their JSONs.
- **CPU**: each episode runs in a fresh env (``num_envs=1``, PhysX CPU), so that its result does
  not depend on the episodes run before it or on which worker ran it; ``workers > 1`` runs them
  in that many spawned processes (``concurrent.futures``; ManiSkill's CPU sim needs ``spawn``).
- **GPU** (``num_envs > 1``, CUDA only): one env with ``sim_backend="physx_cuda"`` and
  ``num_envs`` envs runs a task's seeds batch by batch through the same closed loop.
- **Resume**: every finished episode is written at once, atomically, to
  ``<json stem>_episodes/<env id>/seed_XXXXXX.json``; a rerun with the same settings skips those,
  so a killed run loses only the episodes in flight and repeats none. The summary
  (``report.py``) is rebuilt from the episode files at the end.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import torch
from mani_skill.utils.wrappers.record import RecordEpisode
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.actions import check_action
from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import StepPolicy, make_policy
from physmani_ms.eval.report import summarize, write_summary
from physmani_ms.eval.settings import EvalSettings
from physmani_ms.tasks.envs import make_task_env, parse_seeds
from physmani_ms.tasks.base import check_env_ids
from physmani_ms.tasks.drop_hoop import VARIANTS

VIDEO_SIZE = 256  # px, side of the --video frames (the tasks' human camera)
CONTROL_TIMESTEP = 0.05  # s, one env step of every task (tasks/base.py: 20 Hz control)


def world_model_of(settings: EvalSettings):
    """``settings.world_model`` where a world-model flag is given, else None (the checkpoint's)."""
    return settings.world_model if settings.world_model_preset is not None or settings.world_model_set else None


def check_settings(settings: EvalSettings) -> None:
    """One-line ValueErrors for bad values, before any env is built."""
    check_env_ids(list(settings.env_ids))
    for env_id in settings.env_ids:
        make_policy(settings.policy, env_id, settings.action, settings.horizon, world_model_of(settings),
                    settings.query_every, settings.noise)
    parse_seeds(settings.seeds)
    latency = Latency.parse(settings.latency)
    parse_shard(settings.shard)
    for name in ("query_every", "workers", "num_envs"):
        if getattr(settings, name) < 1:
            raise ValueError(f"invalid {name} {getattr(settings, name)}; allowed: an int >= 1")
    check_action(settings.action, settings.horizon, settings.query_every,
                 None if latency.ms is None else latency.steps(0.0, CONTROL_TIMESTEP))
    if settings.variant is not None:
        if settings.variant not in VARIANTS:
            raise ValueError(f"invalid variant {settings.variant!r}; allowed: {', '.join(VARIANTS)}")
        other = next((e for e in settings.env_ids if not e.startswith("PhysManiDropHoop")), None)
        if other is not None:
            raise ValueError(f"variant {settings.variant!r} is Drop Hoop's; {other!r} has none "
                             "(allowed: PhysManiDropHoop-v1, PhysManiDropHoopHigh-v1)")
    if settings.num_envs > 1 and not torch.cuda.is_available():
        raise ValueError(f"num_envs={settings.num_envs} needs the GPU sim, and CUDA is not available; "
                         "use num_envs=1 with --workers W on CPU")
    if settings.num_envs > 1 and settings.policy in ("expert", "expert-trajectory", "expert-keyposes"):
        raise ValueError(f"policy {settings.policy!r} runs the expert on the CPU sim, one env at a time; "
                         "use num_envs=1 (with --workers W)")


def parse_shard(spec: str) -> tuple[int, int]:
    """``"i/n"`` with 0 <= i < n -> ``(i, n)``."""
    try:
        index, count = (int(part) for part in spec.split("/"))
    except ValueError:
        index, count = -1, 0
    if not 0 <= index < count:
        raise ValueError(f"invalid shard {spec!r}; allowed: 'i/n' with 0 <= i < n, e.g. 0/4")
    return index, count


def jobs(settings: EvalSettings) -> list[tuple[str, int]]:
    """This shard's (env id, seed) pairs."""
    index, count = parse_shard(settings.shard)
    every = [(env_id, seed) for env_id in settings.env_ids for seed in parse_seeds(settings.seeds)]
    return every[index::count]


def episodes_dir(json_path: Path) -> Path:
    return Path(json_path).with_name(Path(json_path).stem + "_episodes")


def videos_dir(json_path: Path, settings: EvalSettings) -> Path | None:
    """Where ``--video`` MP4s go (``<json stem>_videos/``), or None without ``--video``."""
    return Path(json_path).with_name(Path(json_path).stem + "_videos") if settings.video else None


def episode_path(json_path: Path, env_id: str, seed: int) -> Path:
    return episodes_dir(json_path) / env_id / f"seed_{seed:06d}.json"


def make_eval_env(env_id: str, obs_mode: str, settings: EvalSettings, video_dir: Path | None):
    """The env a policy acts in (``pd_joint_pos``, ``state`` mode; a policy that needs rendered
    observations gets them from a second env in its ``obs_mode``, set to the first's state at
    each query: see ``closed_loop.py``), with ``num_envs`` envs on the GPU sim when more than
    one, wrapped in ``RecordEpisode`` (video only) when ``video_dir`` is given."""
    kwargs = dict(obs_mode=obs_mode)
    if settings.speed_scale is not None:
        kwargs["speed_scale"] = settings.speed_scale
    if settings.variant is not None:
        kwargs["variant"] = settings.variant
    if settings.num_envs > 1:
        kwargs.update(num_envs=settings.num_envs, sim_backend="physx_cuda")
    if video_dir is not None:
        kwargs.update(render_mode="rgb_array", render_backend="gpu" if torch.cuda.is_available() else "cpu",
                      human_render_camera_configs=dict(width=VIDEO_SIZE, height=VIDEO_SIZE))
    env = make_task_env(env_id, **kwargs)
    if video_dir is None:
        return env
    steps_per_second = round(1 / env.unwrapped.control_timestep)
    return RecordEpisode(env, output_dir=str(video_dir), save_trajectory=False, save_video=True,
                         save_on_reset=False, video_fps=steps_per_second,
                         max_steps_per_video=env.spec.max_episode_steps if settings.num_envs > 1 else None)


def run_episodes(settings: EvalSettings, env_id: str, seeds: list[int], video_dir: Path | None) -> list[dict]:
    """Evaluate ``seeds`` of ``env_id`` in one env (one seed per sub-env); their records."""
    policy = make_policy(settings.policy, env_id, settings.action, settings.horizon, world_model_of(settings),
                    settings.query_every, settings.noise)
    start = time.perf_counter()
    env = make_eval_env(env_id, "state", settings, video_dir)
    rendered = not isinstance(policy, StepPolicy) and policy.obs_mode != "state"
    observer = make_eval_env(env_id, policy.obs_mode, settings, None) if rendered else None
    try:
        if isinstance(policy, StepPolicy):
            env.reset(seed=seeds[0])
            success, steps, failure = policy.run(env)
            records = [dict(env_id=env_id, seed=seeds[0], success=success, steps=steps, failure=failure,
                            decision_steps=[], charged_latency_steps=[], measured_latency_ms=[],
                            planning_s=None, planning_failures=0, planned_segments=0, late_arrivals=0,
                            late_steps=0, ik_steps=0, ik_error_mm=[], ik_error_deg=[],
                            closest_mm=None, grasp_miss_mm=None, executor_ms_per_step=None)]
        else:
            records = run_closed_loop(env, policy, env_id, seeds, settings.query_every,
                                      Latency.parse(settings.latency), observer)
        if video_dir is not None:
            env.flush_video(name=f"{env_id}_seed{seeds[0]:06d}" + (f"-{seeds[-1]:06d}" if len(seeds) > 1 else ""))
    finally:
        env.close()
        if observer is not None:
            observer.close()
    wall = time.perf_counter() - start
    for record in records:
        record["wall_s"] = round(wall / len(records), 3)
    return records


def share_cores(workers: int) -> None:
    """A worker's torch threads: its share of the machine's cores, at least 1. Each process would
    otherwise start one thread per core, and ``workers`` of them oversubscribe the cores, which
    slows the world model's OpenMP rasteriser most."""
    torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) // workers))


def _run_job(settings: EvalSettings, json_path: Path, env_id: str, seed: int) -> dict:
    """One CPU episode, its record written at once (atomically); run in a worker process."""
    record = run_episodes(settings, env_id, [seed], videos_dir(json_path, settings))[0]
    write_text_atomic(episode_path(json_path, env_id, seed), json.dumps(record, indent=2) + "\n")
    return record


def _check_resumable(settings: EvalSettings, json_path: Path) -> None:
    path = episodes_dir(json_path) / "settings.json"
    wanted = settings.result_settings()
    if path.exists():
        # A setting added since the run was made had its default there.
        found = {**EvalSettings().result_settings(), **json.loads(path.read_text())}
        if found != wanted:
            changed = next(k for k in wanted if found.get(k) != wanted[k])
            raise ValueError(f"{str(episodes_dir(json_path))!r} holds episodes run with {changed}="
                             f"{found.get(changed)!r}, not {wanted[changed]!r}; use another --json")
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(wanted, indent=2) + "\n")


def evaluate(settings: EvalSettings, json_path: Path, progress: bool = True) -> dict:
    """Run (or resume) this shard's episodes and write the summary JSON + Markdown table."""
    check_settings(settings)
    _check_resumable(settings, json_path)
    todo = [(env_id, seed) for env_id, seed in jobs(settings) if not episode_path(json_path, env_id, seed).exists()]
    bar = tqdm(total=len(jobs(settings)), initial=len(jobs(settings)) - len(todo), desc="eval",
               disable=not progress)
    try:
        if settings.num_envs > 1:
            _run_batched(settings, json_path, todo, bar)
        elif settings.workers == 1:
            for env_id, seed in todo:
                _run_job(settings, json_path, env_id, seed)
                bar.update(1)
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(settings.workers, mp_context=context, initializer=share_cores,
                                     initargs=(settings.workers,)) as pool:
                for future in as_completed([pool.submit(_run_job, settings, json_path, *job) for job in todo]):
                    future.result()
                    bar.update(1)
    finally:
        bar.close()
    records = [json.loads(episode_path(json_path, *job).read_text()) for job in jobs(settings)]
    summary = summarize(dict(asdict(settings), env_ids=list(settings.env_ids)), records)
    write_summary(summary, json_path)
    return summary


def _run_batched(settings: EvalSettings, json_path: Path, todo: list[tuple[str, int]], bar) -> None:
    """The GPU path: each task's seeds ``num_envs`` at a time (the last batch padded with its
    last seed, whose extra copies are dropped)."""
    video_dir = videos_dir(json_path, settings)
    n = settings.num_envs
    for env_id in settings.env_ids:
        seeds = [seed for task, seed in todo if task == env_id]
        for first in range(0, len(seeds), n):
            batch = seeds[first:first + n]
            records = run_episodes(settings, env_id, batch + [batch[-1]] * (n - len(batch)), video_dir)
            for record in records[:len(batch)]:
                write_text_atomic(episode_path(json_path, env_id, record["seed"]), json.dumps(record, indent=2) + "\n")
                bar.update(1)
