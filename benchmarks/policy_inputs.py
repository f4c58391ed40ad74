"""What a trained policy reads: its validation error with one input replaced at a time.

On the val samples of its own validation (``validation.py``: the same draw, the same noise
seed), for each checkpoint given:

- ``as recorded``: the samples as they are (the run's own validation figures);
- ``scene of another episode``: each sample's cameras (RGB, depth points, segmentation) and,
  for a dynamics source, its Gaussians, taken from a val sample of another episode at the
  nearest step; the proprioception (the TCP's pose history) and the label stay. A policy that
  finds the target in the scene loses what the target's position tells;
- ``history held``: the two older proprioception rows replaced by the current one (an arm
  that stood still), the scene kept.

    .venv/bin/python benchmarks/policy_inputs.py --policy outputs/train/run/best.pt ...
        [--data outputs/demos] [--env-id PhysManiPickCube-v1]

Writes policy_inputs.{json,md} under --out (default outputs/bench): position (cm, mean over
samples and waypoints, and at waypoints 1 / 8 / last) and rotation (deg) per checkpoint and case;
for a checkpoint with the target probe (``target_weight``), also how far its located target is
from the target's recorded position on the samples as recorded (median and 90th percentile, cm);
with ``phase_origin``, also how far its origin (the located body its predicted phase picks) is
from the recorded pose of the body the true phase acts on, the share of samples whose phase
it predicts right, and on the samples before the grasp how far its located body to grasp is from
that body's recorded pose.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from physmani_ms.policy.checkpoint import load_policy
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.observation import PolicyObservation
from physmani_ms.policy.train import demo_split, make_batch
from physmani_ms.policy.validation import VAL_SEED, draw_samples, waypoint_errors

from bench_report import machine, write_report

CASES = ("as recorded", "scene of another episode", "history held")
SCENE_FIELDS = ("rgb", "xyz", "valid", "segmentation", "gaussians", "components")


def partners(episodes: list[str], steps: np.ndarray) -> list[int]:
    """For each sample, the sample of another episode whose step is nearest (the first such)."""
    out = []
    for i, episode in enumerate(episodes):
        others = [j for j, e in enumerate(episodes) if e != episode]
        out.append(min(others, key=lambda j: abs(int(steps[j]) - int(steps[i]))))
    return out


def replaced(obs: PolicyObservation, case: str, other: PolicyObservation) -> PolicyObservation:
    """``obs`` (a copy, which this changes) with ``case``'s input replaced (``other``: the
    partners' observations, same rows)."""
    if case == "scene of another episode":
        for name in SCENE_FIELDS:
            if getattr(other, name) is not None:
                setattr(obs, name, getattr(other, name))
    elif case == "history held":
        obs.proprio = obs.proprio[:, -1:].expand_as(obs.proprio).clone()
    return obs


def errors(model: ActionPolicy, data: Path, env_id: str, batch_size: int = 8) -> tuple[dict, dict | None]:
    """Each case's :func:`~physmani_ms.policy.validation.waypoint_errors` on ``model``'s val
    samples, and with a target probe its located target's distance to the recorded one (cm)."""
    config = model.config
    dataset = demo_split(config, data, "val", [env_id], None)
    indices = draw_samples(len(dataset), config.val_samples)
    episodes = [dataset.samples[i][1] for i in indices]
    steps = np.array([dataset.samples[i][2] for i in indices])
    partner = partners(episodes, steps)
    generators = {case: torch.Generator().manual_seed(VAL_SEED) for case in CASES}  # each case's noise as validation's
    predicted, truth, probe, origin, phase, grasp = {case: [] for case in CASES}, [], [], [], [], []
    for first in tqdm(range(0, len(indices), batch_size), desc="val batches", leave=False):
        rows = list(range(first, min(first + batch_size, len(indices))))
        batch = make_batch(dataset, [indices[r] for r in rows], torch.device("cpu"), config)
        other = make_batch(dataset, [indices[partner[r]] for r in rows], torch.device("cpu"), config).obs
        truth.append(batch.waypoints.numpy())
        for case in CASES:
            obs = replaced(batch.obs.select(list(range(len(rows)))), case, other)
            waypoints, _, ctx = model.select_action_with_context(obs, batch.instructions, generators[case])
            predicted[case].append(waypoints.numpy())
            if case != "as recorded" or model.target_query is None:
                continue
            with torch.no_grad():
                probe.append(100 * (model.locate_target(ctx) - batch.targets[:, :3]).norm(dim=-1).numpy())
            if config.phase_origin:
                body = torch.where(batch.grasp_sent[:, None], batch.targets[:, :3], batch.grasp_targets[:, :3])
                origin.append(100 * (ctx["origin"] - body).norm(dim=-1).numpy())
                phase.append(((ctx["phase_logit"] > 0) == batch.grasp_sent).numpy())
                before = ~batch.grasp_sent
                grasp.append(100 * (ctx["grasp"][before] - batch.grasp_targets[before, :3]).norm(dim=-1).numpy())
    located = None
    if probe:
        distances = np.concatenate(probe)
        located = dict(median_cm=float(np.median(distances)), p90_cm=float(np.percentile(distances, 90)))
    if origin:
        distances = np.concatenate(origin)
        located.update(origin_median_cm=float(np.median(distances)), origin_p90_cm=float(np.percentile(distances, 90)),
                       phase_accuracy=float(np.concatenate(phase).mean()))
        distances = np.concatenate(grasp)
        located.update(grasp_samples=len(distances), grasp_median_cm=float(np.median(distances)),
                       grasp_p90_cm=float(np.percentile(distances, 90)))
    return {case: waypoint_errors(np.concatenate(predicted[case]), np.concatenate(truth)) for case in CASES}, located


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, nargs="+", required=True)
    parser.add_argument("--data", type=Path, default=Path("outputs/demos"))
    parser.add_argument("--env-id", default="PhysManiPickCube-v1")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    results = {str(path): errors(load_policy(path), args.data, args.env_id) for path in args.policy}
    rows = {name: cases for name, (cases, _) in results.items()}
    probes = {name: located for name, (_, located) in results.items() if located is not None}
    lines = [f"# What the policy reads: {args.env_id} val samples with one input replaced ({machine()})", "",
             "| checkpoint | case | position | at waypoint 1 / 8 / last | rotation |", "|---|---|---|---|---|"]
    for name, cases in rows.items():
        for case, e in cases.items():
            per = e["per_waypoint"]["position_cm"]
            lines.append(f"| {name} | {case} | {e['position_cm']:.2f} cm | {per[0]:.1f} / {per[min(7, len(per) - 1)]:.1f}"
                         f" / {per[-1]:.1f} cm | {e['rotation_deg']:.1f} deg |")
    if probes:
        lines += ["", "| checkpoint | located target to the recorded one: median | 90th percentile |", "|---|---|---|"]
        lines += [f"| {name} | {p['median_cm']:.2f} cm | {p['p90_cm']:.2f} cm |" for name, p in probes.items()]
    phased = {name: p for name, p in probes.items() if "origin_median_cm" in p}
    if phased:
        lines += ["", "| checkpoint | origin to the phase's body: median | 90th percentile | phase right "
                  "| before the grasp: located body to grasp, median | 90th percentile | samples |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {name} | {p['origin_median_cm']:.2f} cm | {p['origin_p90_cm']:.2f} cm | {100 * p['phase_accuracy']:.0f}% "
                  f"| {p['grasp_median_cm']:.2f} cm | {p['grasp_p90_cm']:.2f} cm | {p['grasp_samples']} |"
                  for name, p in phased.items()]
    write_report(args.out, "policy_inputs", dict(policy=[str(p) for p in args.policy], data=str(args.data),
                                                 env_id=args.env_id, machine=machine(), rows=rows, probes=probes),
                 "\n".join(lines))


if __name__ == "__main__":
    main()
