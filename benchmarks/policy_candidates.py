"""What makes the 3DFA trunk learn at small scale: each candidate change trained alone, on the same
data and step budget, scored on the same val samples beside the reference predictors
(``physmani_ms/policy/validation.py``, ``references.py``). ``--over 3dfa`` (the default) trains
each over 3DFA's own training settings (``base``: ``small``'s architecture with
``THREE_DFA_TRAINING``); ``--over small`` over ``small`` as it is (``base`` is then ``small``
itself, and the candidates it already holds, ``relative``, ``lr`` and ``relative_lr``, are left out
unless named).

    .venv/bin/python benchmarks/policy_candidates.py [--data outputs/demos] [--over small]
        [--env-ids PhysManiPickCube-v1] [--steps 1200] [--candidates base lr proprio ...]

Each run is ``physmani-ms train`` with the candidate's settings (``train --set``), under
``--runs/<candidate>`` (default outputs/train/candidates); a killed benchmark resumes its runs.
Writes policy_candidates.{json,md} under --out (default outputs/bench).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from physmani_ms.policy.config import THREE_DFA_TRAINING, policy_config
from physmani_ms.policy.train import train

from bench_report import machine, write_report

CANDIDATES = {
    "base": {},
    "proprio": dict(proprio_features=True),
    "position": dict(position_features=True),
    "lr": dict(lr=5e-4, warmup_steps=100),
    "augment": dict(augment_yaw=0.5, augment_shift=0.05),
    "relative": dict(relative_actions=True),
    "relative_lr": dict(relative_actions=True, lr=5e-4, warmup_steps=100),
    "ddpm": dict(head="ddpm"),
}
"""Candidate -> its PolicyConfig settings over ``base`` (``relative_lr`` is ``small``'s own)."""
OVER = {"3dfa": THREE_DFA_TRAINING, "small": {}}
"""``--over`` -> the settings over ``small`` that every candidate starts from."""


def _cells(errors: dict) -> str:
    return f"{errors['position_cm']:.2f} cm | {errors['rotation_deg']:.1f} deg | {100 * errors['openness']:.0f}%"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("outputs/demos"))
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiPickCube-v1"])
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--over", choices=list(OVER), default="3dfa")
    parser.add_argument("--candidates", nargs="+", choices=list(CANDIDATES),
                        help="default: every candidate that changes a setting of --over's start")
    parser.add_argument("--runs", type=Path, default=None, help="default: outputs/train/candidates[_over_small]")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()
    suffix = "" if args.over == "3dfa" else f"_over_{args.over}"
    args.runs = args.runs or Path(f"outputs/train/candidates{suffix}")

    start = policy_config("small", steps=args.steps, **OVER[args.over])
    args.candidates = args.candidates or [name for name, settings in CANDIDATES.items() if name == "base" or any(
        getattr(start, key) != value for key, value in settings.items())]
    rows = {}
    for name in args.candidates:
        config = replace(start, **CANDIDATES[name])
        config.check()
        log = train(config, args.data, args.env_ids, args.runs / name, resume=True)
        rows[name] = dict(settings=CANDIDATES[name], validation=log["validation"], val=log["val"])
    references = rows[args.candidates[-1]]["validation"]["references"]
    samples = rows[args.candidates[-1]]["validation"]["policy"]["samples"]
    base = "(3DFA's training)" if args.over == "3dfa" else "(`small` as it is)"
    lines = [f"# Policy candidates over {args.over}, {', '.join(args.env_ids)} ({machine()})", "",
             f"`small`'s architecture, chunk protocol (J = 16), {args.steps} steps of batch 8 each, `best.pt` on the same "
             f"{samples} val samples (mean over samples and waypoints).", "",
             "| run | settings | position | rotation | openness |", "|---|---|---|---|---|"]
    for name, row in rows.items():
        settings = " ".join(f"`{k}={v}`" for k, v in row["settings"].items()) or base
        lines.append(f"| {name} | {settings} | {_cells(row['validation']['policy'])} |")
    lines += ["", "Reference predictors on the same samples (fitted on the train split):", "",
              "| reference | position | rotation | openness |", "|---|---|---|---|"]
    lines += [f"| `{name}` | {_cells(errors)} |" for name, errors in references.items()]
    write_report(args.out, f"policy_candidates{suffix}", dict(vars(args) | dict(data=str(args.data), runs=str(args.runs),
                                                                      out=str(args.out)), machine=machine(), rows=rows),
                 "\n".join(lines))


if __name__ == "__main__":
    main()
