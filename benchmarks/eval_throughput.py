"""Closed-loop evaluation throughput and the executor's cost.

1. Episodes per hour of ``physmani-ms eval`` with 1 and with W CPU workers on the same task and
   seeds, in one process run (wall time includes spawning the workers and building a fresh env
   per episode), and a check that both give the same episodes.
2. The loop's own cost per env step (``--loop-policy``, default ``expert-trajectory`` in the
   chunk protocol), in this process, one episode per seed: its executor (delivery, IK,
   bookkeeping), its planning, and ``env.step`` itself, the baseline, timed around the call.

    .venv/bin/python benchmarks/eval_throughput.py [--env-id PhysManiInsertPeg-v1] [--seeds 0-15]
        [--policy expert] [--workers 2] [--loop-policy expert-trajectory]

Writes eval_throughput.{json,md} under --out (default outputs/bench). Absolute rates and times
belong to the machine they were measured on; compare the ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gymnasium as gym

from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.harness import evaluate
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import make_policy
from physmani_ms.eval.settings import EvalSettings
from physmani_ms.tasks.envs import make_task_env, parse_seeds

from bench_report import machine, write_report

TIMING = ("wall_s", "planning_s", "measured_latency_ms", "executor_ms_per_step")


class StepTimer(gym.Wrapper):
    """Sums the wall time of ``env.step`` calls."""

    def __init__(self, env):
        super().__init__(env)
        self.seconds, self.calls = 0.0, 0

    def step(self, action):
        start = time.perf_counter()
        out = super().step(action)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def loop_cost(env_id: str, seeds: list[int], policy_name: str, action: str) -> dict:
    """Per env step over the episodes of ``seeds``: ms of executor, planning and ``env.step``."""
    policy = make_policy(policy_name, env_id, action)
    executor = planning = stepping = 0.0
    steps = 0
    for seed in seeds:
        env = StepTimer(make_task_env(env_id))
        try:
            record = run_closed_loop(env, policy, env_id, [seed], 10, Latency.parse("0"))[0]
        finally:
            env.close()
        executor += record["executor_ms_per_step"] * record["steps"] / 1000
        planning += record["planning_s"]
        stepping += env.seconds
        steps += env.calls
    return dict(policy=policy_name, action=action, steps=steps, executor_ms=1000 * executor / steps,
                planning_ms=1000 * planning / steps, env_step_ms=1000 * stepping / steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="PhysManiInsertPeg-v1")
    parser.add_argument("--seeds", default="0-15")
    parser.add_argument("--policy", default="expert")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--loop-policy", default="expert-trajectory")
    parser.add_argument("--loop-action", default="chunk", choices=("chunk", "keypose"))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    rows, results = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, args.workers):
            settings = EvalSettings((args.env_id,), args.seeds, args.policy, workers=workers,
                                    action="keypose" if args.policy == "expert-keyposes" else "chunk")
            start = time.perf_counter()
            summary = evaluate(settings, Path(tmp) / f"workers{workers}.json")
            seconds = time.perf_counter() - start
            episodes = len(summary["episodes"])
            rows[workers] = dict(seconds=seconds, episodes=episodes, episodes_per_hour=3600 * episodes / seconds,
                                 success_rate=summary["mean_success_rate"])
            results[workers] = [{k: v for k, v in e.items() if k not in TIMING} for e in summary["episodes"]]
    same = results[1] == results[args.workers]
    where = machine()
    lines = [f"# Eval throughput, {args.env_id}, policy {args.policy}, seeds {args.seeds} ({where})", "",
             "| workers | episodes | seconds | episodes / hour | x 1 worker | success |", "|---|---|---|---|---|---|"]
    for workers, row in rows.items():
        lines.append(f"| {workers} | {row['episodes']} | {row['seconds']:.1f} | {row['episodes_per_hour']:.0f} "
                     f"| {row['episodes_per_hour'] / rows[1]['episodes_per_hour']:.2f} | {100 * row['success_rate']:.0f}% |")
    lines += ["", f"Same per-episode results with 1 and {args.workers} workers: {'yes' if same else 'NO'}."]
    cost = loop_cost(args.env_id, parse_seeds(args.seeds), args.loop_policy, args.loop_action)
    lines += ["", f"## The loop's own cost per env step, policy {cost['policy']} ({cost['action']}), "
                  f"{cost['steps']} steps", "", "| part | ms per env step | x env.step |", "|---|---|---|"]
    for part in ("executor_ms", "planning_ms", "env_step_ms"):
        lines.append(f"| {part.removesuffix('_ms').replace('_', '.')} | {cost[part]:.3f} "
                     f"| {cost[part] / cost['env_step_ms']:.2f} |")
    result = dict(vars(args), out=str(args.out), machine=where, rows=rows, same_results=same, loop_cost=cost)
    write_report(args.out, "eval_throughput", result, "\n".join(lines))


if __name__ == "__main__":
    main()
