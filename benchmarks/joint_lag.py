"""How far the Panda's achieved joints lag the ``pd_joint_pos`` targets the executor sends: the lag
a forecast from the commanded plan must model (``WorldModel.predict(h, robot=...)``).

    .venv/bin/python benchmarks/joint_lag.py [--env-ids A B] [--seeds 0 1 2]

Runs each task's expert, records every step's commanded arm target and the arm's joints after
the step, and for delays d = 0, 0.5, ... 3 steps scores the rule "the joints after a step are the
target sent d steps before" (linear between two targets for a fractional d): the mean distance
(rad, over the 7 arm joints and the steps from the fifth on) from the achieved joints.
Writes ``joint_lag.{json,md}`` under --out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from bench_report import machine, write_report
from physmani_ms.experts import expert_for
from physmani_ms.tasks.envs import make_task_env

ARM = 7
DELAYS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # steps
FIRST = 4  # the first step scored: every delay has its targets there


class _Recorder(gym.Wrapper):
    """Keeps each step's commanded arm target and the arm's joints after the step."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.targets, self.joints = [], []

    def step(self, action):
        out = self.env.step(action)
        self.targets.append(np.asarray(torch.as_tensor(action).reshape(-1)[:ARM].cpu(), dtype=np.float64))
        self.joints.append(self.env.unwrapped.agent.robot.get_qpos()[0, :ARM].cpu().numpy().astype(np.float64))
        return out


def lag_errors(targets: np.ndarray, joints: np.ndarray, delay: float) -> float:
    """Mean |q_t - target_{t - delay}| (rad) over the steps t >= FIRST, the same steps for every
    delay; a fractional delay interpolates linearly between the two targets around it."""
    if len(targets) <= FIRST:
        raise ValueError(f"{len(targets)} steps leave none from step {FIRST} on to score")
    whole, part = int(np.floor(delay)), delay - np.floor(delay)
    t = np.arange(FIRST, len(targets))
    sent = (1 - part) * targets[t - whole] + part * targets[t - whole - 1]
    return float(np.abs(joints[t] - sent).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiPickCube-v1", "PhysManiPlaceCup-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()
    rows = {}
    for env_id in args.env_ids:
        errors = {d: [] for d in DELAYS}
        for seed in args.seeds:
            recorder = _Recorder(make_task_env(env_id))
            recorder.reset(seed=seed)
            expert_for(env_id)(recorder).run()
            recorder.close()
            targets, joints = np.array(recorder.targets), np.array(recorder.joints)
            for d in DELAYS:
                errors[d].append(lag_errors(targets, joints, d))
        rows[env_id] = {d: float(np.mean(e)) for d, e in errors.items()}
    lines = [f"# Joint lag behind the pd_joint_pos targets ({machine()}, seeds {args.seeds})", "",
             "| task | " + " | ".join(f"delay {d:g} (mrad)" for d in DELAYS) + " |", "|---|" + "---:|" * len(DELAYS)]
    for env_id, row in rows.items():
        lines.append(f"| {env_id} | " + " | ".join(f"{1000 * row[d]:.1f}" for d in DELAYS) + " |")
    write_report(args.out, "joint_lag", {"seeds": args.seeds, "machine": machine(), "rows": {e: {f"{d:g}": v for d, v in r.items()} for e, r in rows.items()}}, "\n".join(lines))


if __name__ == "__main__":
    main()
