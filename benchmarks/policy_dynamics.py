"""The policy's dynamics sources compared on the same validation samples: ``none``, ``oracle``
and ``world_model`` (paper Table 4's question, at CPU scale), with inference time per keyframe
in one process, the world model's own update time reported apart.

Protocol (everything resumes: runs continue from ``last.pt``, features are cached per episode);
both stages train ``small`` with ``--set``'s settings over it:
1. stage 1: the ``none`` backbone on every train demo of the tasks, ``--stage1-steps``;
2. world-model features (``physmani-ms wm-features``) of the first ``--train-episodes`` train
   (default: all) and ``--val-episodes`` val demos per task, the main CPU cost;
3. stage 2, ``--stage2-steps`` on those train demos from the stage-1 ``best.pt``, once per
   source of ``--sources``: ``oracle``, ``world_model``, and ``none`` (the control: the backbone
   fine-tuned as long, on the same demos, at the same 0.1x lr);
4. each ``best.pt`` (stage 1's too) on the same val samples (``policy/validation.py``): waypoint
   position (cm), rotation (deg), openness accuracy and ms per sample (batch 8, noise fixed).

    .venv/bin/python benchmarks/policy_dynamics.py [--data outputs/demos]
        [--env-ids PhysManiPickCube-v1 PhysManiInsertPeg-v1] [--train-episodes N] [--val-episodes 10]
        [--sources none oracle world_model] [--set augment_yaw=0.5 augment_shift=0.05]

Writes policy_dynamics.{json,md} under --out (default outputs/bench), runs under --runs
(default outputs/train/dynamics). Absolute times belong to the machine; compare the ratios.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from physmani_ms.config_overrides import apply_overrides, parse_overrides
from physmani_ms.policy.config import policy_config
from physmani_ms.world_model.config import world_model_config
from physmani_ms.policy.features import cost_table, world_model_dir
from physmani_ms.policy.checkpoint import load_policy
from physmani_ms.policy.train import demo_split, policy_errors, train, write_features
from physmani_ms.policy.validation import draw_samples

from bench_report import machine, write_report

SOURCES = ("none", "oracle", "world_model")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("outputs/demos"))
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiPickCube-v1", "PhysManiInsertPeg-v1"])
    parser.add_argument("--train-episodes", type=int, default=None, help="default: all")
    parser.add_argument("--val-episodes", type=int, default=10)
    parser.add_argument("--stage1-steps", type=int, default=2400)
    parser.add_argument("--stage2-steps", type=int, default=600)
    parser.add_argument("--world-model-preset", default="small")
    parser.add_argument("--sources", nargs="+", default=list(SOURCES), choices=SOURCES)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="PolicyConfig settings over small for both stages, e.g. augment_yaw=0.5")
    parser.add_argument("--runs", type=Path, default=Path("outputs/train/dynamics"))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    stage1 = args.runs / "stage1_none"
    base = apply_overrides(policy_config("small", world_model=world_model_config(args.world_model_preset)),
                           parse_overrides(args.set, "augment_yaw=0.5"))
    base.check()
    train(replace(base, steps=args.stage1_steps), args.data, args.env_ids, stage1, resume=True)
    episodes = (args.train_episodes, args.val_episodes)
    runs = {"stage 1 (none)": stage1}
    for source in args.sources:
        run = args.runs / f"stage2_{source}"
        train(replace(base, dynamics=source, steps=args.stage2_steps), args.data, args.env_ids, run, resume=True,
              episodes=episodes, init=stage1 / "best.pt")
        runs[f"stage 2 ({source})"] = run

    val = demo_split(base, args.data, "val", args.env_ids, args.val_episodes)
    indices = draw_samples(len(val), base.val_samples)
    rows = {}
    for name, run in runs.items():
        model = load_policy(run / "best.pt")
        write_features(model.config, [val.samples[i] for i in indices])
        rows[name] = dict(policy_errors(model, val, indices, 8, torch.device("cpu")), run=str(run),
                          dynamics=model.config.dynamics)
    backbone_ms = rows.get("stage 2 (none)", rows["stage 1 (none)"])["ms_per_sample"]
    task_dirs = sorted({task_dir for task_dir, _, _ in val.samples})
    where = machine()
    demos = lambda n, split: f"every {split} demo" if n is None else f"the first {n} {split} demos"  # noqa: E731
    lines = [f"# Policy dynamics sources, {', '.join(args.env_ids)} ({where})", "",
             f"Stage 1: {args.stage1_steps} steps on every train demo; stage 2: {args.stage2_steps} steps on "
             f"{demos(args.train_episodes, 'train')} per task. Validation: {demos(args.val_episodes, 'val')} per task, "
             f"{len(indices)} samples. Settings over `small`: {' '.join(args.set) or 'none'}.", "",
             "| policy (`best.pt`) | position | rotation | openness | ms / sample | x backbone |",
             "|---|---|---|---|---|---|"]
    for name, row in rows.items():
        lines.append(f"| {name} | {row['position_cm']:.1f} cm | {row['rotation_deg']:.1f} deg | "
                     f"{100 * row['openness']:.1f}% | {row['ms_per_sample']:.0f} | "
                     f"{row['ms_per_sample'] / backbone_ms:.2f} |")
    if "world_model" in args.sources:
        lines += ["", "World-model features (the world model's own time, not in the ms / sample above):", "",
                  cost_table(task_dirs, base.world_model)]
    write_report(args.out, "policy_dynamics", dict(
        vars(args) | dict(data=str(args.data), runs=str(args.runs), out=str(args.out)), machine=where, rows=rows,
        features=[str(world_model_dir(d, base.world_model)) for d in task_dirs]), "\n".join(lines))


if __name__ == "__main__":
    main()
