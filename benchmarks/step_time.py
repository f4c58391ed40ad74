"""ms per env.step of every PhysMani env id in the state and rgbd modes, beside ManiSkill's own
PickCube-v1 fitted with the same four 128x128 cameras, measured in one process.

    .venv/bin/python benchmarks/step_time.py [--state-steps 200] [--rgbd-steps 20] [--out outputs/bench]

Writes step_time.json and step_time.md (a table with the ratio to PickCube-v1) under --out.
Absolute times belong to the machine they were measured on; compare the ratios.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gymnasium as gym
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from tqdm import tqdm

import physmani_ms  # noqa: F401
from physmani_ms.tasks import ALL_ENV_IDS
from physmani_ms.tasks.base import fixed_camera_configs

from bench_report import machine, write_report

BASELINE = "PickCube-v1 (4 cams)"


class FourCameraPickCube(PickCubeEnv):
    """ManiSkill's PickCube-v1 with PhysMani's four fixed cameras instead of its one."""

    @property
    def _default_sensor_configs(self):
        return fixed_camera_configs(128)


def time_steps(env, steps: int, warmup: int = 3) -> float:
    """Mean ms per step over ``steps`` random-action steps, after ``warmup`` untimed ones."""
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(warmup):
        env.step(env.action_space.sample())
    start = time.perf_counter()
    for _ in range(steps):
        env.step(env.action_space.sample())
    return 1000 * (time.perf_counter() - start) / steps


def make(name: str, obs_mode: str):
    if name == BASELINE:
        return FourCameraPickCube(obs_mode=obs_mode)
    return gym.make(name, obs_mode=obs_mode)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--state-steps", type=int, default=200)
    parser.add_argument("--rgbd-steps", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    parser.add_argument("--env-ids", nargs="*", default=ALL_ENV_IDS)
    args = parser.parse_args()
    torch.set_num_threads(max(1, os.cpu_count() or 1))

    results = {}
    names = [BASELINE, *args.env_ids]
    for name in tqdm(names, desc="step time", unit="env"):
        results[name] = {}
        for mode, steps in (("state", args.state_steps), ("rgbd", args.rgbd_steps)):
            env = make(name, mode)
            try:
                results[name][mode] = time_steps(env, steps)
            finally:
                env.close()

    base = results[BASELINE]
    lines = [
        f"Machine: {machine()}, torch {torch.__version__}, "
        f"{'CPU sim, GPU renderer' if torch.cuda.is_available() else 'no GPU (CPU sim, lavapipe renderer)'}. "
        f"{args.state_steps} state / {args.rgbd_steps} rgbd steps per env.",
        "",
        "| env id | state ms/step | x baseline | rgbd ms/step | x baseline |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        lines.append(f"| {name} | {r['state']:.2f} | {r['state'] / base['state']:.2f} | "
                     f"{r['rgbd']:.1f} | {r['rgbd'] / base['rgbd']:.2f} |")
    write_report(args.out, "step_time", results, "\n".join(lines))


if __name__ == "__main__":
    main()
