"""Each candidate speed-up of the world model's update measured alone: ms per update and the
target's tracking against the simulator, for ``small`` and for ``small`` with each variant's
settings, on the same recorded expert streams, in one process.

    .venv/bin/python benchmarks/world_model_speedups.py [--env-ids A B] [--seed 0] [--frames 60] \\
        [--variants NAME ...]

Tracking is ``wm-eval``'s horizon 0 (the target's Gaussians after each update against frame 0's
target points carried by the simulator's pose): its mean and worst ``traj_err`` over the stream.
The bodies that the simulator never moves (the table, the ground, fixtures): the worst one's
Gaussians' mean distance from their canonical place at the end and at any update, and the mean
speed of their velocities (``velocity_components``: ``f_vel``'s, zero where the model holds them
still; ``wm-eval``'s ``still_drift_*`` and ``still_speed_cm_s``).
Time is the mean of ``UpdateReport.ms`` over the stream's updates (the canonical fit excluded).
Absolute times belong to the machine; compare the ratios to ``small`` in the same run. Writes
``world_model_speedups.{json,md}`` under --out; streams are cached under ``<out>/streams``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from bench_report import machine, write_report
from physmani_ms.world_model_eval.evaluation import WorldModelEvalSettings, evaluate_stream
from physmani_ms.world_model_eval.streams import cached_stream

CUTS = {"update.views": 4, "update.history_gaussians": 0, "recovery.icp_points": 0, "recovery.refit_iters": None}
VARIANTS = {  # each undoes one of small's cuts for the CPU (docs/world_model.md, "Time per update"), or cuts more
    "small": {},
    "every view per iteration (4, not 2)": {"update.views": 4},
    "the history term on every Gaussian (not 450)": {"update.history_gaussians": 0},
    "ICP on every point (not 512 per id)": {"recovery.icp_points": 0},
    "f_vel refit after a move in T steps (not 2)": {"recovery.refit_iters": None},
    "none of the four cuts": CUTS,
    "T = 6 velocity iterations (not 7)": {"update.velocity_iters": 6},
    "T' = 1 refinement (not 2)": {"update.refine_iters": 1},
    "T = 8 velocity iterations (not 7)": {"update.velocity_iters": 8},
    "1 view per iteration (not 2)": {"update.views": 1},
    "no still bodies held": {"update.hold_still": False},
    "no cuts, no still bodies held": {**CUTS, "update.hold_still": False},
}



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiPickCube-v1", "PhysManiPlaceCup-v1"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    rows = {}
    for env_id in args.env_ids:
        stream = cached_stream(args.out / "streams", env_id, args.seed, args.frames)
        for name in tqdm(args.variants, desc=env_id):
            settings = WorldModelEvalSettings((env_id,), horizon=1, frames=args.frames, methods=("ours",),
                                              overrides=VARIANTS[name])
            result = evaluate_stream(stream, settings)
            tracking, drift, speed = (result.samples["ours"]["0"]["traj_err"], result.still_drift["ours"],
                                      result.still_speed["ours"])
            rows[(env_id, name)] = dict(ms=sum(result.ms["ours"]) / len(result.ms["ours"]),
                                        traj_err=sum(tracking) / len(tracking), traj_err_max=max(tracking),
                                        still_drift_end=drift[-1], still_drift_max=max(drift),
                                        still_speed=sum(speed) / len(speed))
    lines = [f"# World-model speed-ups, each alone ({machine()}, seed {args.seed}, {args.frames} frames)", "",
             f"| task | variant | ms / update | x {args.variants[0]} | tracking mean (cm) | tracking max (cm) "
             "| still bodies' drift, end / max (mm) | their speed (cm/s) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for (env_id, name), row in rows.items():
        base = rows[(env_id, args.variants[0])]["ms"]  # the first variant asked for (small by default)
        lines.append(f"| {env_id} | {name} | {row['ms']:.0f} | {row['ms'] / base:.2f} | {100 * row['traj_err']:.2f} | "
                     f"{100 * row['traj_err_max']:.2f} | {1000 * row['still_drift_end']:.1f} / "
                     f"{1000 * row['still_drift_max']:.1f} | {100 * row['still_speed']:.2f} |")
    write_report(args.out, "world_model_speedups", {"seed": args.seed, "frames": args.frames, "machine": machine(),
                                                   "rows": [dict(env_id=e, variant=v, **r) for (e, v), r in rows.items()]},
                 "\n".join(lines))


if __name__ == "__main__":
    main()
