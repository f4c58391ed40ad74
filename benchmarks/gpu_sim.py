"""GPU-sim check and throughput of every PhysMani env id with many parallel envs (needs CUDA).

    .venv/bin/python benchmarks/gpu_sim.py [--num-envs 256] [--steps 100] [--out outputs/bench]

For each id it builds ``num_envs`` envs on ManiSkill's GPU sim (``physx_cuda``), resets them
with distinct seeds, steps them with zero actions, and checks in every env what the CPU tests
check in one: the fixture's driven joints follow the closed-form law (so the drive targets do
reach the GPU sim), and the envs differ (seeded randomisation is per env). It reports env-steps
per second beside ManiSkill's PickCube-v1 with the same envs, and writes gpu_sim.{json,md}.
On a machine without CUDA it says so and exits 0 without running anything.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import torch
from tqdm import tqdm

import physmani_ms  # noqa: F401  (registers the env ids)
from physmani_ms.tasks import ALL_ENV_IDS

from bench_report import write_report

BASELINE = "PickCube-v1"


def run(env_id: str, num_envs: int, steps: int) -> dict:
    env = gym.make(env_id, num_envs=num_envs, sim_backend="physx_cuda", obs_mode="state")
    try:
        env.reset(seed=list(range(num_envs)))
        u = env.unwrapped
        action = torch.zeros(env.action_space.shape, device=u.device)
        env.step(action)
        torch.cuda.synchronize()
        start = time.perf_counter()
        worst = 0.0
        for _ in range(steps):
            env.step(action)
            if env_id != BASELINE:
                law = u.motion.state(u.sim_time)[0]
                worst = max(worst, float((u.fixture_drive.qpos() - law).abs().max()))
        torch.cuda.synchronize()
        elapsed = time.perf_counter() - start
        result = {"env_steps_per_s": num_envs * steps / elapsed}
        if env_id != BASELINE:
            params = u._motion_params
            result.update(max_joint_error_vs_law=worst,
                          distinct_laws=int(torch.unique(params, dim=0).shape[0]))
        return result
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    parser.add_argument("--env-ids", nargs="*", default=ALL_ENV_IDS)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("gpu_sim: no CUDA device here; the GPU-sim check needs one (nothing was run).")
        return

    results = {}
    for env_id in tqdm([BASELINE, *args.env_ids], desc="gpu sim", unit="env"):
        results[env_id] = run(env_id, args.num_envs, args.steps)
    base = results[BASELINE]["env_steps_per_s"]
    lines = [f"GPU: {torch.cuda.get_device_name()}, {args.num_envs} envs, {args.steps} steps each.", "",
             "| env id | env-steps/s | x PickCube-v1 | max joint error vs law | distinct laws |",
             "|---|---:|---:|---:|---:|"]
    for env_id, r in results.items():
        lines.append(f"| {env_id} | {r['env_steps_per_s']:.0f} | {r['env_steps_per_s'] / base:.2f} | "
                     f"{r.get('max_joint_error_vs_law', float('nan')):.4f} | {r.get('distinct_laws', '-')} |")
    write_report(args.out, "gpu_sim", results, "\n".join(lines))


if __name__ == "__main__":
    main()
