"""How many demos ManiSkill's own ``replay_trajectory`` converts to other control modes: collect N
demos per task (state mode, as ``physmani-ms collect --observations none``), then run

    python -m mani_skill.trajectory.replay_trajectory --traj-path OUT/<env_id>/trajectory.h5 \
        -c <control mode> --use-first-env-state --save-traj

per control mode, as a user would, and count the demos it saved (those that still succeed when
the recorded joint targets are re-expressed as the new controller's actions). Controllers that
keep a target in the env state (``pd_ee_target_delta_pose``) are left out: ManiSkill 3.0.1's
``--save-traj`` then fails with ``KeyError: 'controller'`` on these pd_joint_pos datasets.

    .venv/bin/python benchmarks/demo_conversion.py [--num 10] [--env-ids ...] [--control-modes ...]

Writes demo_conversion.{json,md} under --out (default outputs/bench); the demos go to
--demos (default outputs/bench/demo_conversion), where a rerun resumes them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import h5py
from tqdm import tqdm

import physmani_ms  # noqa: F401
from physmani_ms.data.collect import collect

from bench_report import write_report

ENV_IDS = ("PhysManiPickCube-v1", "PhysManiInsertPeg-v1", "PhysManiPlaceCup-v1")
CONTROL_MODES = ("pd_ee_delta_pose", "pd_ee_delta_pos", "pd_ee_pose")


def convert(task_dir: Path, control_mode: str) -> list[int]:
    """Run ``replay_trajectory`` into ``control_mode``; the seeds of the demos it saved."""
    traj = task_dir / "trajectory.h5"
    run = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(traj),
                          "-c", control_mode, "--use-first-env-state", "--save-traj"],
                         capture_output=True, text=True)
    if run.returncode != 0:
        errors = [line for line in run.stderr.splitlines() if "Error" in line] or ["(no error line)"]
        raise RuntimeError(f"replay_trajectory -c {control_mode} failed on {traj}: {errors[-1]}")
    out = f"trajectory.state.{control_mode}.physx_cpu"
    seeds = [ep["episode_seed"] for ep in json.loads((task_dir / f"{out}.json").read_text())["episodes"]]
    with h5py.File(task_dir / f"{out}.h5", "r") as f:
        assert len(f) == len(seeds), f"{task_dir / out}.h5 and .json disagree"
    return seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num", type=int, default=10, help="demos per task")
    parser.add_argument("--env-ids", nargs="+", default=list(ENV_IDS))
    parser.add_argument("--control-modes", nargs="+", default=list(CONTROL_MODES))
    parser.add_argument("--demos", type=Path, default=Path("outputs/bench/demo_conversion"))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    results = {}
    for env_id in tqdm(args.env_ids, desc="tasks"):
        task_dir = collect(env_id, args.num, args.demos, observations=None, progress=False)
        results[env_id] = {mode: convert(task_dir, mode) for mode in args.control_modes}

    lines = [f"# Demos converted by replay_trajectory ({args.num} per task, from pd_joint_pos, "
             "--use-first-env-state)", "",
             "| env id | " + " | ".join(args.control_modes) + " |", "|---|" + "---|" * len(args.control_modes)]
    for env_id, modes in results.items():
        lines.append(f"| {env_id} | " + " | ".join(f"{len(modes[m])}/{args.num}" for m in args.control_modes) + " |")
    write_report(args.out, "demo_conversion", dict(num=args.num, converted_seeds=results), "\n".join(lines))


if __name__ == "__main__":
    main()
