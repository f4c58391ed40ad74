"""Collapse onto the static slot over seeds of the synthetic rigid scene (tests/synthetic_scene.py):
how often it happens, and whether every one is detected and recovered.

For each seed, a model with that seed is fitted on a block moving at 0.3 m/s (and, for the
second half of the seeds, also turning at 2 rad/s) and updated ``--updates`` times. After every
update an independent check, from the scene's closed-form pose, asks whether the block is left
collapsed: its Gaussians' mean static-slot weight above ``collapse_static`` while their centroid
is more than ``collapse_error`` from the truth. Reported per configuration (``small`` as it is,
with f_code alone, and the paper's update, where the collapse was first seen): collapses detected and recovered
(``UpdateReport.collapsed``), updates left collapsed after the check (should be 0), and the
final tracking error.

    .venv/bin/python benchmarks/world_model_collapse.py [--seeds 20] [--updates 10]

Writes ``<out>/collapse.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err
from physmani_ms.world_model.config import PAPER_UPDATE, world_model_config
from physmani_ms.world_model.online import WorldModel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the synthetic scene lives with the tests
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene  # noqa: E402

from bench_report import write_report  # noqa: E402

CONFIGS = {"small": {}, "small, f_code alone (no label codes)": {"update.label_codes": False},
           "the paper's update (none of ours' additions)": PAPER_UPDATE}


def episode(scene: RigidScene, seed: int, updates: int, overrides: dict) -> dict:
    cfg = world_model_config("small", {**SYNTHETIC, **overrides, "seed": seed})
    model = WorldModel(cfg)
    model.fit_canonical(scene.frame(0.0))
    target = model.gaussians.labels == TARGET_ID
    n = int(target.sum())
    truth = BodyAttachment(model.gaussians.means[target], scene.pose(0.0).expand(n, 7))
    detected, left, errors = 0, 0, []
    for k in range(1, updates + 1):
        report = model.update(scene.frame(k * DT), k * DT)
        detected += TARGET_ID in report.collapsed
        error = traj_err(model.gaussians.means[target], truth.at(scene.pose(k * DT).expand(n, 7)))
        static = float(model.codes().detach()[target, -1].mean())
        left += static > cfg.recovery.collapse_static and error > cfg.recovery.collapse_error
        errors.append(error)
    return dict(seed=seed, detected=detected, left_collapsed=left, final_error=errors[-1], max_error=max(errors))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/world_model"))
    args = parser.parse_args()
    scenes = {"translating": RigidScene(velocity=(0.3, 0.0, 0.0)), "turning": RigidScene(velocity=(0.3, 0.0, 0.0), yaw_rate=2.0)}
    results = {}
    for name, overrides in CONFIGS.items():
        rows = []
        for seed in tqdm(range(args.seeds), desc=name):
            scene = scenes["translating" if seed < args.seeds // 2 else "turning"]
            rows.append(episode(scene, seed, args.updates, overrides))
        results[name] = rows
    lines = [f"Synthetic rigid scene, {args.seeds} seeds (first half translating at 0.3 m/s, second half also turning at "
             f"2 rad/s), {args.updates} updates each; device cpu ({torch.get_num_threads()} threads).", "",
             "| config | seeds with a collapse detected | collapses detected and recovered | updates left collapsed | "
             "final traj. err. mean (m) | worst traj. err. (m) |", "|---|---|---|---|---|---|"]
    for name, rows in results.items():
        lines.append(f"| {name} | {sum(r['detected'] > 0 for r in rows)} | {sum(r['detected'] for r in rows)} | "
                     f"{sum(r['left_collapsed'] for r in rows)} | {sum(r['final_error'] for r in rows) / len(rows):.4f} | "
                     f"{max(r['max_error'] for r in rows):.4f} |")
    write_report(args.out, "collapse", results, "\n".join(lines))


if __name__ == "__main__":
    main()
