"""Closed-loop evaluation throughput: episodes per hour of ``physmani-ms eval`` with 1 and with
W CPU workers on the same task and seeds, in one process run (wall time includes spawning the
workers and building a fresh env per episode), and a check that both give the same episodes.

    .venv/bin/python benchmarks/eval_throughput.py [--env-id PhysManiInsertPeg-v1] [--seeds 0-15]
        [--policy expert] [--workers 2]

Writes eval_throughput.{json,md} under --out (default outputs/bench). Absolute rates belong to
the machine they were measured on; compare the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.eval.harness import evaluate
from physmani_ms.eval.settings import EvalSettings

TIMING = ("wall_s", "planning_s", "measured_latency_ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="PhysManiInsertPeg-v1")
    parser.add_argument("--seeds", default="0-15")
    parser.add_argument("--policy", default="expert")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    rows, results = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, args.workers):
            settings = EvalSettings((args.env_id,), args.seeds, args.policy, workers=workers)
            start = time.perf_counter()
            summary = evaluate(settings, Path(tmp) / f"workers{workers}.json")
            seconds = time.perf_counter() - start
            episodes = len(summary["episodes"])
            rows[workers] = dict(seconds=seconds, episodes=episodes, episodes_per_hour=3600 * episodes / seconds,
                                 success_rate=summary["mean_success_rate"])
            results[workers] = [{k: v for k, v in e.items() if k not in TIMING} for e in summary["episodes"]]
    same = results[1] == results[args.workers]
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    lines = [f"# Eval throughput, {args.env_id}, policy {args.policy}, seeds {args.seeds} ({machine})", "",
             "| workers | episodes | seconds | episodes / hour | x 1 worker | success |", "|---|---|---|---|---|---|"]
    for workers, row in rows.items():
        lines.append(f"| {workers} | {row['episodes']} | {row['seconds']:.1f} | {row['episodes_per_hour']:.0f} "
                     f"| {row['episodes_per_hour'] / rows[1]['episodes_per_hour']:.2f} | {100 * row['success_rate']:.0f}% |")
    lines += ["", f"Same per-episode results with 1 and {args.workers} workers: {'yes' if same else 'NO'}."]
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "eval_throughput.json",
                      json.dumps(dict(vars(args), out=str(args.out), machine=machine, rows=rows, same_results=same),
                                 indent=2) + "\n")
    write_text_atomic(args.out / "eval_throughput.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
