"""Where a trained policy's grasp goes wrong: its first close, against the expert's on the same seed.

For each (id, seed), the expert runs first in a fresh env (``record_expert``) and its first
close is kept: the commanded TCP target of the first step whose gripper command is closed. The
checkpoint then runs in the closed loop (``run_closed_loop``, 0 ms latency, fixed noise, as
``physmani-ms eval``), traced at every query, with the simulator's poses beside it (privileged,
analysis only). Up to the policy's first close command:

- ``located``: how far its located body to grasp (``phase_origin``: the grasp probe; else the
  target probe) is from that body's position (cm; the median over the queries, and each);
- ``after_grasp_queries``: the queries whose phase logit says "after the grasp" (``phase_origin``
  only);
- ``planned``: the waypoint the loop executed with its first close command (from the chunk of
  the last query before it), against the expert's first close (cm; the body to grasp has not
  moved yet on the tasks whose two bodies (``BODIES``) differ, the only ones taken, so the
  expert's world position is the reference), split into its horizontal and vertical parts;
- ``executed``: the TCP as that command is sent, against the expert's first close, and
  ``tracking``, against the planned waypoint (cm).

    .venv/bin/python benchmarks/grasp_approach.py --policy outputs/train/run/best.pt \
        --env-ids PhysManiInsertPeg-v1 PhysManiDropHoop-v1 --seeds 7,12,14 [--out outputs/bench]

Seeds: ``physmani-ms eval``'s forms, the same for every id, or ``first:N`` for the first N test
seeds of each id's ``outputs/demos/<id>/split.json``. Writes grasp_approach.{json,md} under
--out, per episode and as medians per id.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from physmani_ms.data.bodies import BODIES, task_name
from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.harness import make_eval_env
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import CheckpointPolicy, record_expert
from physmani_ms.eval.settings import EvalSettings
from physmani_ms.experts.base import CLOSED
from physmani_ms.tasks.envs import parse_seeds

from bench_report import machine, write_report


class FirstClose(gym.Wrapper):
    """Keeps the TCP position (world m) and the steps taken as the first action that commands the
    gripper closed is sent."""

    def reset(self, **kwargs):
        self.tcp, self.step_index, self.steps = None, None, 0
        return super().reset(**kwargs)

    def step(self, action):
        if self.tcp is None and action[-1] == CLOSED:
            self.tcp = self.unwrapped.agent.tcp_pose.p[0].cpu().numpy().astype(np.float64)
            self.step_index = self.steps
        self.steps += 1
        return super().step(action)


class TracedPolicy(CheckpointPolicy):
    """A checkpoint policy (one env) that keeps, at each query, its located bodies, phase logit and
    chunk beside the simulator's body positions."""

    def reset(self, seeds, env_id):
        super().reset(seeds, env_id)
        self.grasped = BODIES[task_name(env_id)][0]
        self.trace = []

    def query(self, task, obs, env_ids, step, proprio):
        actions = super().query(task, obs, env_ids, step, proprio)
        captured = self.last_context
        located = captured["grasp"] if "grasp" in captured else captured["target"]
        body = getattr(task, self.grasped).pose.p[0].cpu().numpy().astype(np.float64)
        action = actions[0]
        self.trace.append(dict(
            step=step, body=body, located=located[0].detach().cpu().numpy().astype(np.float64),
            phase_logit=float(captured["phase_logit"][0]) if "phase_logit" in captured else None,
            poses=action.poses[:, :3]))
        return actions


def episode(policy: TracedPolicy, settings: EvalSettings, env_id: str, seed: int) -> dict:
    """One traced episode's figures (module docstring); cm."""
    expert = record_expert(env_id, seed)
    expert_close = expert.waypoints[np.flatnonzero(~expert.gripper_open)[0], :3]
    env = FirstClose(make_eval_env(env_id, "state", settings, None))
    observer = make_eval_env(env_id, policy.obs_mode, settings, None)
    try:
        record = run_closed_loop(env, policy, env_id, [seed], settings.query_every, Latency.parse("0"), observer)[0]
        executed = env.tcp
    finally:
        env.close()
        observer.close()
    t = env.step_index
    before = [q for q in policy.trace if t is None or q["step"] <= t]
    located = [100 * np.linalg.norm(q["located"] - q["body"]) for q in before]
    last = before[-1]  # the command executed at step t (0 ms latency), held past its last waypoint
    planned = None if t is None else last["poses"][min(t - last["step"], len(last["poses"]) - 1)]
    cm = lambda a, b: None if a is None or b is None else round(100 * float(np.linalg.norm(a - b)), 2)  # noqa: E731
    return dict(
        env_id=env_id, seed=seed, success=record["success"], expert_success=expert.success,
        located_cm=round(float(np.median(located)), 2), located_per_query_cm=[round(float(d), 2) for d in located],
        after_grasp_queries=sum(q["phase_logit"] is not None and q["phase_logit"] > 0 for q in before),
        queries_to_close=len(before), close_step=t,
        planned_cm=cm(planned, expert_close),
        planned_horizontal_cm=cm(None if planned is None else planned[:2], expert_close[:2]),
        planned_vertical_cm=None if planned is None else round(100 * float(planned[2] - expert_close[2]), 2),
        executed_cm=cm(executed, expert_close), tracking_cm=cm(executed, planned),
        expert_close_to_body_cm=round(100 * float(np.linalg.norm(expert_close - before[0]["body"])), 2))


FIELDS = ("located_cm", "planned_cm", "planned_horizontal_cm", "planned_vertical_cm", "executed_cm",
          "tracking_cm", "expert_close_to_body_cm")


def summary(episodes: list[dict]) -> dict:
    """Per field, the median over the episodes that have it."""
    out = dict(episodes=len(episodes), successes=sum(e["success"] for e in episodes),
               closed=sum(e["executed_cm"] is not None for e in episodes))
    for field in FIELDS:
        values = [e[field] for e in episodes if e[field] is not None]
        out[field] = round(float(np.median(values)), 2) if values else None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--env-ids", nargs="+", required=True)
    parser.add_argument("--seeds", default="first:10")
    parser.add_argument("--data", default="outputs/demos")
    parser.add_argument("--out", default="outputs/bench")
    args = parser.parse_args()
    torch.set_num_threads(2)
    static = [env_id for env_id in args.env_ids if len(set(BODIES[task_name(env_id)])) == 2]
    if static != args.env_ids:
        allowed = ", ".join(f"PhysMani{name}[High]-v1" for name, (a, b) in BODIES.items() if a != b)
        raise SystemExit(f"invalid --env-ids {' '.join(sorted(set(args.env_ids) - set(static)))}: their body to grasp "
                         f"is the moving target, so the expert's close is no fixed reference; allowed: {allowed}")
    jobs = []
    for env_id in args.env_ids:
        if args.seeds.startswith("first:"):
            split = json.loads((Path(args.data) / env_id / "split.json").read_text())
            seeds = split["test"]["seeds"][:int(args.seeds.removeprefix("first:"))]
        else:
            seeds = parse_seeds(args.seeds)
        jobs += [(env_id, seed) for seed in seeds]
    settings = EvalSettings(policy=args.policy)
    policies = {env_id: TracedPolicy(args.policy, env_id) for env_id in args.env_ids}  # reset per episode
    episodes = [episode(policies[env_id], settings, env_id, seed)
                for env_id, seed in tqdm(jobs, desc="grasp_approach")]
    per_id = {env_id: summary([e for e in episodes if e["env_id"] == env_id]) for env_id in args.env_ids}
    rows = ["| id | successes | closed | located (cm) | planned close to the expert's | horizontal | vertical "
            "| executed close to the expert's | executed to planned | expert's close to the body |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for env_id, s in per_id.items():
        rows.append(f"| {env_id} | {s['successes']}/{s['episodes']} | {s['closed']} | "
                    + " | ".join(str(s[f]) for f in FIELDS) + " |")
    write_report(Path(args.out), "grasp_approach", dict(policy=args.policy, machine=machine(), per_id=per_id,
                                                         episodes=episodes),
                 "\n".join([f"# Grasp approach of {args.policy}", "",
                            "Medians over each id's episodes (cm); see benchmarks/grasp_approach.py.", "", *rows]))


if __name__ == "__main__":
    main()
