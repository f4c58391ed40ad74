"""Run an expert over seeds: the ``physmani-ms expert`` job (a JSON report and a table)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.experts import expert_for
from physmani_ms.tasks.envs import make_task_env, parse_seeds


def evaluate_expert(env_id: str, seeds: list[int], progress: bool = True) -> dict:
    """Run the expert of ``env_id`` once per seed, each in a fresh env (so that an episode does
    not depend on the seeds run before it, as in collection): the report ``{"env_id",
    "episodes": [{"seed", "success", "steps", "wall_s", "failure"}], "success_rate"}``; wall
    time includes making the env."""
    expert_cls = expert_for(env_id)
    episodes = []
    for seed in tqdm(seeds, desc=env_id, disable=not progress):
        start = time.perf_counter()
        env = make_task_env(env_id)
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
