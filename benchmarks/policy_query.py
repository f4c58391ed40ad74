"""The policy's query time at batch 1, what the closed loop pays every ``query_every`` steps:
``ActionPolicy.select_action`` on real val samples, timed in one process for

- each checkpoint given (``--policy RUN/best.pt ...``), in its own settings;
- the ``small`` backbone (``none``) against the same trunk with the future-aware module
  (``oracle``; ``world_model`` runs the same module on other Gaussians), at random weights, so
  that the module's cost is a ratio against the backbone run beside it (the issue's goal:
  at most 1.3x at ``small``).

    .venv/bin/python benchmarks/policy_query.py [--policy outputs/train/run/best.pt]
        [--data outputs/demos] [--env-id PhysManiPickCube-v1] [--queries 20]

Writes policy_query.{json,md} under --out (default outputs/bench). Each time is the median over
``--queries`` queries after two warm-up queries, on ``torch.get_num_threads()`` threads; the
observation's loading is outside the timing. Absolute times belong to the machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch
from tqdm import tqdm

from physmani_ms.policy.checkpoint import load_policy
from physmani_ms.policy.config import PolicyConfig, policy_config
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.train import demo_split, make_batch, write_features
from physmani_ms.policy.validation import VAL_SEED, draw_samples

from bench_report import machine, write_report


def query_ms(model: ActionPolicy, config: PolicyConfig, data: Path, env_id: str, queries: int) -> float:
    """Median ms of one batch-1 ``select_action`` over ``queries`` val samples of ``env_id``."""
    dataset = demo_split(config, data, "val", [env_id], None)
    indices = draw_samples(len(dataset), queries + 2)
    write_features(config, [dataset.samples[i] for i in indices], progress=False)
    generator = torch.Generator().manual_seed(VAL_SEED)
    times = []
    model.eval()
    with torch.no_grad():
        for index in tqdm(indices, desc=f"{config.dynamics} queries", leave=False):
            batch = make_batch(dataset, [index], torch.device("cpu"), config)
            start = time.perf_counter()
            model.select_action(batch.obs, batch.instructions, generator)
            times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times[2:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, nargs="*", default=[])
    parser.add_argument("--data", type=Path, default=Path("outputs/demos"))
    parser.add_argument("--env-id", default="PhysManiPickCube-v1")
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    torch.manual_seed(0)
    rows = {}
    for path in args.policy:
        model = load_policy(path)
        rows[str(path)] = dict(config=model.config.to_dict(),
                               ms=query_ms(model, model.config, args.data, args.env_id, args.queries))
    backbone = policy_config("small")
    for dynamics in ("none", "oracle"):
        config = replace(backbone, dynamics=dynamics)
        rows[f"small, {dynamics}, random weights"] = dict(
            config=config.to_dict(), ms=query_ms(ActionPolicy(config), config, args.data, args.env_id, args.queries))
    none, oracle = rows["small, none, random weights"]["ms"], rows["small, oracle, random weights"]["ms"]

    lines = [f"# Policy query time at batch 1, {args.env_id} val samples ({machine()}, "
             f"{torch.get_num_threads()} threads)", "",
             f"Median of {args.queries} queries (`select_action`, {backbone.flow_steps} flow steps at `small`).", "",
             "| policy | action | dynamics | ms per query |", "|---|---|---|---|"]
    for name, row in rows.items():
        config = row["config"]
        lines.append(f"| {name} | {config['action']} (J = {config['horizon']}) | {config['dynamics']} | {row['ms']:.0f} |")
    lines += ["", f"The future-aware module: {oracle / none:.2f}x the backbone's query time (goal at `small`: <= 1.3x)."]
    write_report(args.out, "policy_query", dict(vars(args) | dict(policy=[str(p) for p in args.policy],
                                                                  data=str(args.data), out=str(args.out)),
                                                machine=machine(), threads=torch.get_num_threads(), rows=rows,
                                                module_ratio=oracle / none), "\n".join(lines))


if __name__ == "__main__":
    main()
