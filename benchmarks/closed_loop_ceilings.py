"""The closed loop's ceilings: how much of the expert's success the timed executor keeps.

Runs ``physmani-ms eval`` over every id on the test-split seeds of a 160-seed collection
(``split_seeds(range(160))["test"]``, 40 seeds) for:
- ``expert-trajectory`` (chunks of the expert's commanded TCP targets) at latency 0 and 250 ms;
- ``expert-keyposes`` (its keyposes with their recorded steps, the paper's protocol made timed);
and tabulates them per id beside the expert's own success on the same seeds (recorded by the
ceilings, which run the expert first), each with its 95% Wilson interval, plus the executor's
planned segments, late arrivals and failure classes.

    .venv/bin/python benchmarks/closed_loop_ceilings.py [--workers 2] [--out outputs/eval/ceilings]

Each run resumes from its episode files (``physmani-ms eval``'s), so a killed run loses only the
episodes in flight. Writes one summary JSON + Markdown per run and ``ceilings.{json,md}``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from physmani_ms.data.collect import split_seeds
from physmani_ms.eval.harness import evaluate
from physmani_ms.eval.report import rate_cell
from physmani_ms.eval.settings import EvalSettings
from physmani_ms.tasks.base import ALL_ENV_IDS

from bench_report import write_report

RUNS = {  # name: (policy, action, latency ms)
    "traj0": ("expert-trajectory", "chunk", "0"),
    "traj250": ("expert-trajectory", "chunk", "250"),
    "kp0": ("expert-keyposes", "keypose", "0"),
}
LABELS = {"expert": "expert", "traj0": "expert-trajectory, 0 ms", "traj250": "expert-trajectory, 250 ms",
          "kp0": "expert-keyposes timed, 0 ms"}


def table(columns: dict[str, dict[str, list[bool]]], summaries: dict[str, dict]) -> str:
    names = list(columns)
    lines = ["# Closed-loop ceilings: success [95% interval, %], 40 test-split seeds per id", "",
             "| env id | " + " | ".join(LABELS[n] for n in names) + " |", "|---|" + "---|" * len(names)]
    for env_id in ALL_ENV_IDS:
        lines.append(f"| {env_id} | " + " | ".join(rate_cell(columns[n][env_id]) for n in names) + " |")
    means = [f"**{100 * np.mean([np.mean(columns[n][e]) for e in ALL_ENV_IDS]):.1f}**" for n in names]
    lines.append("| **mean** | " + " | ".join(means) + " |")
    lines += ["", "| run | planned segments | late arrivals | planning failures | failures (unsolved episodes) |",
              "|---|---|---|---|---|"]
    for name, summary in summaries.items():
        eps = summary["episodes"]
        failures = {}
        for e in eps:
            if not e["success"]:
                failures[e["failure"]] = failures.get(e["failure"], 0) + 1
        lines.append(f"| {LABELS[name]} | {sum(e.get('planned_segments', 0) for e in eps)} "
                     f"| {sum(e.get('late_arrivals', 0) for e in eps)} | {sum(e['planning_failures'] for e in eps)} "
                     f"| {', '.join(f'{k}: {v}' for k, v in sorted(failures.items())) or '-'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("outputs/eval/ceilings"))
    args = parser.parse_args()

    seeds = ",".join(map(str, split_seeds(list(range(160)))["test"]))
    summaries = {}
    for name, (policy, action, latency) in RUNS.items():
        settings = EvalSettings(tuple(ALL_ENV_IDS), seeds, policy, action, latency=latency, workers=args.workers)
        summaries[name] = evaluate(settings, args.out / f"{name}.json")
    by_id = lambda summary, key="success": {e: [bool(r[key]) for r in summary["episodes"] if r["env_id"] == e]  # noqa: E731
                                            for e in ALL_ENV_IDS}
    columns = {"expert": by_id(summaries["traj0"], "expert_success"), **{n: by_id(s) for n, s in summaries.items()}}
    write_report(args.out, "ceilings", {n: {e: float(np.mean(v)) for e, v in c.items()} for n, c in columns.items()},
                 table(columns, summaries))


if __name__ == "__main__":
    main()
