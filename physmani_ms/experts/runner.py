"""Run an expert over seeds: the ``physmani-ms expert`` job (a JSON report and a table)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import gymnasium as gym
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.experts import expert_for


def parse_seeds(spec: str) -> list[int]:
    """``"0-99"`` (inclusive range), ``"3,5,8"`` or a mix (``"0-4,10"``) -> a list of seeds."""
    seeds: list[int] = []
    try:
        for part in spec.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    except ValueError:
        raise ValueError(f"invalid seeds {spec!r}; allowed: 'A-B' (inclusive), 'A,B,C' or a mix, non-negative ints") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"invalid seeds {spec!r}; allowed: 'A-B' (inclusive), 'A,B,C' or a mix, non-negative ints")
    return seeds


def make_expert_env(env_id: str, **kwargs) -> gym.Env:
    """The env an expert acts in: ``state`` obs, ``pd_joint_pos``, no renderer unless asked."""
    kwargs.setdefault("obs_mode", "state")
    kwargs.setdefault("render_backend", "none" if kwargs["obs_mode"] in ("state", "state_dict") else "cpu")
    return gym.make(env_id, control_mode="pd_joint_pos", **kwargs)


def evaluate_expert(env_id: str, seeds: list[int], progress: bool = True) -> dict:
    """Run the expert of ``env_id`` once per seed, each in a fresh env (so that an episode does
    not depend on the seeds run before it, as in collection): the report ``{"env_id",
    "episodes": [{"seed", "success", "steps", "wall_s", "failure"}], "success_rate"}``; wall
    time includes making the env."""
    expert_cls = expert_for(env_id)
    episodes = []
    for seed in tqdm(seeds, desc=env_id, disable=not progress):
        start = time.perf_counter()
        env = make_expert_env(env_id)
        try:
            env.reset(seed=seed)
            outcome = expert_cls(env).run()
        finally:
            env.close()
        episodes.append(dict(seed=seed, success=outcome.success, steps=outcome.steps,
                             wall_s=round(time.perf_counter() - start, 3), failure=outcome.failure))
    rate = sum(e["success"] for e in episodes) / len(episodes)
    return dict(env_id=env_id, episodes=episodes, success_rate=rate)


def report_table(report: dict) -> str:
    """A Markdown summary: success rate, mean steps and wall time, and the failed seeds."""
    eps = report["episodes"]
    failed = [e for e in eps if not e["success"]]
    mean = lambda k: sum(e[k] for e in eps) / len(eps)  # noqa: E731
    lines = [
        "| env id | episodes | success | mean steps | mean wall s | failed seeds |",
        "|---|---|---|---|---|---|",
        f"| {report['env_id']} | {len(eps)} | {100 * report['success_rate']:.1f}% | {mean('steps'):.1f} "
        f"| {mean('wall_s'):.2f} | {', '.join(str(e['seed']) for e in failed) or '-'} |",
    ]
    reasons = sorted({e["failure"] for e in failed})
    return "\n".join(lines + [f"- {r}" for r in reasons])


def run_expert_job(env_id: str, seeds: str, json_path: Path | None) -> dict:
    report = evaluate_expert(env_id, parse_seeds(seeds))
    print(report_table(report))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(report, indent=2) + "\n")
    return report
