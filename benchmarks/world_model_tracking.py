"""What the target's Gaussians do, update by update, on one expert stream: the displacement of
their centroid against the simulator's, its error, the spread of the Gaussians, and their mean
static-slot weight (and every Gaussian's), for ``small`` with any settings over it.

    .venv/bin/python benchmarks/world_model_tracking.py --env-id PhysManiPickCube-v1 --seed 0 \\
        --frames 16 --set update.label_codes=false update.lambda_points=0 update.lambda_rigidity=0 update.velocity_window=0 \\
        recovery.relocate_error=0

This is how the issue's diagnosis was made (README, world-model section): with the paper's
update alone, Pick Cube's cube Gaussians sink into the table (their centroid goes 5.6 cm down
while the cube slides 6.4 cm along the table) instead of sliding. Prints a Markdown table.
"""

from __future__ import annotations

import argparse

from physmani_ms.config_overrides import parse_overrides
from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model_eval.streams import record_stream


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-id", default="PhysManiPickCube-v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--every", type=int, default=5, help="print every N-th update (and the last)")
    parser.add_argument("--set", nargs="*", default=[], help="KEY=VALUE world-model settings over small, by dotted path")
    args = parser.parse_args()
    stream = record_stream(args.env_id, args.seed, args.frames)
    model = WorldModel(world_model_config("small", parse_overrides(args.set, "update.label_codes=false")))
    model.fit_canonical(stream.frames[0], stream.known_poses(0, model.config))
    target = model.gaussians.labels == stream.target_id
    ids = model.gaussians.labels[target]
    truth = BodyAttachment(model.gaussians.means[target], stream.body_poses(0, ids))
    start_true, start = truth.at(stream.body_poses(0, ids)).mean(0), model.canonical_means[target].mean(0)
    fmt = lambda v: "(" + ", ".join(f"{x:+.3f}" for x in v.tolist()) + ")"  # noqa: E731
    print(f"{args.env_id} seed {args.seed}, settings over small: {args.set or 'none'}\n")
    print("| update | t (s) | true displacement (m) | Gaussians' displacement (m) | error (m) | spread (m) | "
          "static weight, target | static weight, all | collapsed ids | relocated ids |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k in range(1, len(stream.frames)):
        report = model.update(stream.frames[k], k * stream.dt, stream.known_poses(k, model.config))
        if k % args.every and k != len(stream.frames) - 1 and not report.collapsed:
            continue
        true = truth.at(stream.body_poses(k, ids))
        now = model.gaussians.means[target].detach()
        static = model.codes().detach()[:, -1]
        print(f"| {k} | {k * stream.dt:.2f} | {fmt(true.mean(0) - start_true)} | {fmt(now.mean(0) - start)} | "
              f"{traj_err(now, true):.4f} | {fmt(now.std(0))} | {float(static[target].mean()):.3f} | "
              f"{float(static.mean()):.3f} | {report.collapsed or '-'} | {report.relocated or '-'} |")


if __name__ == "__main__":
    main()
