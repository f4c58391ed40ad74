"""The world model's figures for the issue report, in one run (resumable):

1. **Streams**: ``--episodes`` expert streams (seeds ``--seed``, +1, ...) of ``--frames`` frames
   per task (default: the eight normal ids, five seeds each), recorded once and cached under
   ``<out>/streams``.
2. **Ablation**: ours (and ``static``, its reconstruction held still) on the same streams, for
   the paper's update alone and for each of ours' additions alone and together
   (``ABLATIONS``): tracking after each update and traj_err at +5/+10 against the truth.
3. **Table 2**: every method (``--methods``, default all of ``wm-eval``'s) with the ``small``
   preset on the same streams; figures of episode 0 per task; and the table against issue 33's
   goals, ours / static at +5 and +10 over all seeds with the spread of the seeds' own ratios
   (:func:`goals_table`).
4. **Time**: ms per update of ours on one stream, in one process: ``small`` (native and torch
   rasterisers, and ``compile=True``) and ``paper`` (its canonical stage shortened to
   ``--paper-canonical-iters``, which leaves the Gaussian count and the update's cost as they
   are); freegave-online's time per update over ours', from (3).
5. **Bounds** (written first; ``--bounds-only`` stops there): extrapolations of the target's
   true centroid, and a spin-blind tracker where the target has a spin axis
   (:mod:`physmani_ms.world_model_eval.forecast_bounds`).

    .venv/bin/python benchmarks/world_model.py [--env-ids A B] [--episodes 5] [--frames 60]

Writes ``<out>/world_model.{json,md}``, ``<out>/bounds.md``, ``<out>/ablation.md``, ``<out>/wm_eval.{json,md}`` and
``<out>/<env_id>/*.png``. Each (config, episode) result is cached under ``<out>/episodes``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from mani_skill.utils.registration import REGISTERED_ENVS
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.config_overrides import config_to_dict, setting
from physmani_ms.world_model.config import PAPER_UPDATE, world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model_eval import report
from physmani_ms.world_model_eval.evaluation import METHODS, WorldModelEvalSettings, aggregate, cached_episodes, forecasters
from physmani_ms.world_model_eval.forecast_bounds import RULES, extrapolation_errors, spin_blind_errors, true_target_centroids
from physmani_ms.world_model_eval.streams import cached_stream

from bench_report import write_report

HORIZONS = (1, 5, 10)  # of the bounds (section 5)
TASKS = ("PhysManiPickCube-v1", "PhysManiDepositRubbish-v1", "PhysManiInsertPeg-v1", "PhysManiPlaceCup-v1",
         "PhysManiPushButton-v1", "PhysManiDropHoop-v1", "PhysManiBeatBuzz-v1", "PhysManiRemoveCup-v1")  # the normal ids


def paper_update_with(*names: str) -> dict:
    """The paper's update with ``names`` (of ours' additions, dotted paths) set as ``small`` has them."""
    return {**PAPER_UPDATE, **{name: setting(world_model_config("small"), name) for name in names}}


SMALL_UPDATE = world_model_config("small").update
ABLATIONS = {
    f"paper's update (T={SMALL_UPDATE.velocity_iters}, T'={SMALL_UPDATE.refine_iters})": PAPER_UPDATE,
    "+ label codes": paper_update_with("update.label_codes"),
    "+ rigidity": paper_update_with("update.lambda_rigidity"),
    "+ point term": paper_update_with("update.lambda_points"),
    "+ history term": paper_update_with("update.velocity_window"),
    "+ relocation": paper_update_with("recovery.relocate_error"),
    "+ Gaussians drawn at the frame's resolution": paper_update_with("canonical.native_init"),
    "all but the history term": {"update.velocity_window": 0},
    "all but relocation": {"recovery.relocate_error": 0.0},
    "small (the default)": {},
    "small, relocation by translation only": {"recovery.relocate_rotation": False},
    "small + known robot poses": {"known_poses": True},
    "small + known robot poses, relocation by translation only": {"known_poses": True, "recovery.relocate_rotation": False},
    "small + known robot poses, no relocation": {"known_poses": True, "recovery.relocate_error": 0.0},
    "small at 128 px": {"image_size": 128},
    "small, forecasts with the velocity held": {"forecast_velocity": "held"},
    "small, points at image_size": {"native_points": False},
    "small + canonical registration": {"canonical.register": True},
    "small, no turn cap": {"recovery.max_spin": 1e6},
    "small, points at image_size, no turn cap, relocation at 5 mm, no points offset, Gaussians at image_size, "
    "collapse check at 1 cm": {"native_points": False, "canonical.register": False, "recovery.max_spin": 1e6,
                               "recovery.relocate_error": 0.005, "canonical.offset_points": False,
                               "canonical.native_init": False, "recovery.collapse_error": 0.01},
    "small, no points offset": {"canonical.offset_points": False},
    "small, no points offset + canonical registration": {"canonical.offset_points": False, "canonical.register": True},
    "small, relocation at 5 mm": {"recovery.relocate_error": 0.005},
    "small, relocation at 5 mm, no points offset, Gaussians at image_size, collapse check at 1 cm":
        {"recovery.relocate_error": 0.005, "canonical.offset_points": False, "canonical.native_init": False,
         "recovery.collapse_error": 0.01},
    "small, Gaussians drawn at image_size": {"canonical.native_init": False},
    "small, collapse check at 1 cm": {"recovery.collapse_error": 0.01},
}



def run(settings: WorldModelEvalSettings, streams: dict, out: Path, tag: str, figures: bool = False) -> tuple[dict, dict]:
    """Every task's summary (:func:`aggregate`) of ``settings`` over ``streams`` (per task, its
    streams of seeds ``settings.seed``, +1, ...), and each episode's alone ({env_id: [summary per
    seed]}), cached per episode under ``<out>/episodes/<tag>``."""
    fitted = sum(m.fitted for m in forecasters(settings.methods))
    tasks, per_seed = {}, {}
    for env_id in settings.env_ids:
        by_seed = {stream.seed: stream for stream in streams[env_id]}
        with tqdm(total=fitted * settings.episodes * (settings.frames - 2), desc=f"{tag} {env_id}", leave=False) as bar:
            episodes = cached_episodes(settings, env_id, by_seed.__getitem__, out / "episodes" / tag,
                                       out / env_id if figures else None, bar)
        tasks[env_id] = aggregate(settings, env_id, episodes)
        per_seed[env_id] = [aggregate(settings, env_id, [episode]) for episode in episodes]
    return tasks, per_seed


def update_ms(stream, config) -> list[float]:
    """ms of each update of a model with ``config`` over ``stream`` (canonical fit on frame 0)."""
    model = WorldModel(config)
    model.fit_canonical(stream.frames[0])
    times = []
    for k in tqdm(range(1, len(stream.frames)), desc=f"updates ({config.rasterizer or 'default'} rasteriser)", leave=False):
        times.append(model.update(stream.frames[k], k * stream.dt).ms)
    return times


def cached_timing(args, stream, tasks: dict) -> dict:
    """ms per update on the first frames of ``stream`` (kept in ``<out>/timing.json`` for a rerun
    with the same arguments) and freegave-online / ours from ``tasks``."""
    key = dict(env_id=stream.env_id, seed=stream.seed, frames=args.timing_frames, paper_frames=args.paper_frames,
               paper_canonical_iters=args.paper_canonical_iters, paper_torch=args.paper_torch,
               presets={name: config_to_dict(world_model_config(name)) for name in ("small", "paper")})
    path = args.out / "timing.json"
    if path.exists() and json.loads(path.read_text())["key"] == key:
        timing = json.loads(path.read_text())["timing"]
    else:
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        cut = lambda n: type(stream)(**{**stream.__dict__, "frames": stream.frames[:n]})  # noqa: E731
        small = cut(args.timing_frames)
        runs = {"small, native": update_ms(small, world_model_config("small", {"rasterizer": "native"})),
                "small, torch": update_ms(small, world_model_config("small", {"rasterizer": "torch"})),
                "small, native, compile=True": update_ms(small, world_model_config("small", {"rasterizer": "native", "compile": True}))}
        short = {"canonical.iters": args.paper_canonical_iters, "canonical.densify_at": args.paper_canonical_iters * 6 // 7}
        runs["paper, native"] = update_ms(cut(args.paper_frames), world_model_config("paper", {"rasterizer": "native", **short}))
        if args.paper_torch:
            runs["paper, torch"] = update_ms(cut(args.paper_frames), world_model_config("paper", {"rasterizer": "torch", **short}))
        timing = {
            "device": "cuda" if torch.cuda.is_available() else f"cpu ({torch.get_num_threads()} threads)",
            "env_id": stream.env_id, "seed": stream.seed, "paper_canonical_iters": args.paper_canonical_iters,
            "runs": {name: {"updates": len(ms) - 1, "ms_per_update": mean(ms[1:]), "first_update_ms": ms[0]}
                     for name, ms in runs.items()},
            "torch_over_native_small": mean(runs["small, torch"][1:]) / mean(runs["small, native"][1:]),
        }
        write_text_atomic(path, json.dumps({"key": key, "timing": timing}, indent=2))
    timing["freegave_over_ours"] = {env: s["methods"]["freegave_online"]["ms_per_update"] / s["methods"]["ours"]["ms_per_update"]
                                    for env, s in tasks.items() if "freegave_online" in s["methods"]}
    return timing


def ablation_table(results: dict) -> str:
    lines = ["| setting | task | tracking err. mean (m) | tracking err. max (m) | ours +5 (m) | static +5 (m) | "
             "ours +10 (m) | static +10 (m) | ours / static at +10 | collapses | relocations | ms / update |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, tasks in results.items():
        for env_id, s in tasks.items():
            ours, static = s["methods"]["ours"], s["methods"]["static"]
            h = lambda entry, k: entry.get(f"h{k}", {}).get("traj_err", float("nan"))  # noqa: E731
            lines.append(f"| {name} | {env_id.removeprefix('PhysMani').removesuffix('-v1')} | {ours['h0']['traj_err']:.4f} | "
                         f"{ours['h0']['traj_err_max']:.4f} | {h(ours, 5):.4f} | {h(static, 5):.4f} | {h(ours, 10):.4f} | "
                         f"{h(static, 10):.4f} | {h(ours, 10) / h(static, 10):.2f} | {ours['collapses']} | {ours['relocations']} | "
                         f"{ours['ms_per_update']:.0f} |")
    return "\n".join(lines) + "\n"


def timing_lines(timing: dict, args) -> list[str]:
    lines = [f"Device: {timing['device']}; {timing['env_id']} seed {timing['seed']}, one process; `paper` with its canonical "
             f"stage shortened to {args.paper_canonical_iters} iterations (same Gaussian count).\n",
             "| preset, rasteriser | updates | ms per update | first update ms |", "|---|---:|---:|---:|"]
    for name, r in timing["runs"].items():
        lines.append(f"| {name} | {r['updates']} | {r['ms_per_update']:.0f} | {r['first_update_ms']:.0f} |")
    lines += ["", f"- torch / native, `small`: {timing['torch_over_native_small']:.2f}"]
    for env, ratio in timing["freegave_over_ours"].items():
        lines.append(f"- freegave-online / ours, ms per update, {env}: {ratio:.2f}")
    return lines


def spin_axis(env_id: str) -> tuple[float, float, float] | None:
    """The task's ``moving_target_spin_axis`` (body frame; None: every turn of its target shows)."""
    return REGISTERED_ENVS[env_id].cls.moving_target_spin_axis


def bounds(streams: dict, window: int) -> dict:
    """{env_id: {rule: {h: mean error (m)}}}, the errors averaged over the task's streams; for a
    task whose target has a spin axis, also ``"spin_blind"``: :func:`spin_blind_errors` averaged."""
    mean = lambda values: sum(values) / len(values)
    out = {}
    for env_id, task_streams in streams.items():
        true = [true_target_centroids(s) for s in task_streams]
        runs = [extrapolation_errors(c, HORIZONS, window) for c in true]
        out[env_id] = {rule: {h: mean([r[rule][h] for r in runs]) for h in HORIZONS} for rule in RULES}
        axis = spin_axis(env_id)
        if axis is not None:
            blind = [spin_blind_errors(c, true_target_centroids(s, spin_axis=axis), HORIZONS, window)
                     for c, s in zip(true, task_streams)]
            out[env_id]["spin_blind"] = {"tracking": mean([b["tracking"] for b in blind]),
                                         **{part: {h: mean([b[part][h] for b in blind]) for h in HORIZONS}
                                            for part in ("forecast", "static")}}
    return out


def bounds_table(results: dict, window: int) -> str:
    lines = [f"Extrapolations of the target's true centroid (const_vel_w: over {window} frames); error / static's error. "
             "Spin-blind: a tracker that knows the target's every pose but its turn about its own symmetry axis "
             "(`moving_target_spin_axis`), with perfect foresight otherwise; its error at the present (a floor of "
             "tracking) and its forecasts' error over its own state held still (a floor of ours / static).\n",
             "| task | static +1 / +5 / +10 (m) | " + " | ".join(f"{rule} / static, +1 / +5 / +10" for rule in RULES[1:])
             + " | spin-blind: present (m); over its static, +1 / +5 / +10 |",
             "|---|---|" + "---|" * len(RULES)]
    for env_id, r in results.items():
        static = r["static"]
        cells = [" / ".join(f"{static[h]:.4f}" for h in HORIZONS)]
        cells += [" / ".join(f"{r[rule][h] / static[h]:.2f}" for h in HORIZONS) for rule in RULES[1:]]
        blind = r.get("spin_blind")
        cells.append(f"{blind['tracking']:.4f}; " + " / ".join(f"{blind['forecast'][h] / blind['static'][h]:.2f}" for h in HORIZONS)
                     if blind else "no spin axis")
        lines.append(f"| {env_id.removeprefix('PhysMani').removesuffix('-v1')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ratio(summary: dict, method: str, h: int) -> float:
    """``method``'s traj_err over static's at +``h`` in a summary of :func:`aggregate` (nan where either is missing)."""
    def error(name: str) -> float:
        return summary["methods"].get(name, {}).get(f"h{h}", {}).get("traj_err") or float("nan")
    return error(method) / error("static")


def best_bound(bound: dict, h: int = 10) -> float:
    """The lowest error over static's at +``h`` of any forecast from the true past motion (:func:`bounds`'s rules, and
    the spin-blind tracker's where the task has one)."""
    candidates = [bound[rule][h] / bound["static"][h] for rule in RULES[1:]]
    if "spin_blind" in bound:
        candidates.append(bound["spin_blind"]["forecast"][h] / bound["spin_blind"]["static"][h])
    return min(candidates)


def goal_at_10(bound: dict) -> float:
    """Issue 33's goal for ours / static at +10: 0.6, or 1.15x the best past-motion bound where that is over 0.52."""
    best = best_bound(bound)
    return 1.15 * best if best > 0.52 else 0.6


def goals_table(tasks: dict, per_seed: dict, bound: dict) -> str:
    """Per task: ours / static at +5 and +10 over all seeds' samples, with the lowest and highest
    of the seeds' own ratios; the goal at +10; ``ours_action`` / static at +10; tracking mean and
    worst; ms per update. Then the mean of ours / static at +10 over the tasks (goal <= 0.45)."""
    def cell(env_id: str, method: str, h: int) -> str:
        seeds = [ratio(summary, method, h) for summary in per_seed[env_id]]
        return f"{ratio(tasks[env_id], method, h):.2f} ({min(seeds):.2f}-{max(seeds):.2f})"

    lines = ["Ratios of traj_err over all the seeds' samples, in brackets the lowest and the highest of the seeds' own "
             "ratios. The goal at +10 is 0.6, or 1.15x `bounds.md`'s best past-motion bound where that is over 0.52.\n",
             "| task | seeds | ours / static +5 | ours / static +10 | goal +10 | met | ours_action / static +10 | "
             "tracking mean / max (cm) | ms / update |", "|---|---|---|---|---:|---|---|---|---:|"]
    at_10 = []
    for env_id, summary in tasks.items():
        ours, goal = summary["methods"]["ours"], goal_at_10(bound[env_id])
        at_10.append(ratio(summary, "ours", 10))
        action = cell(env_id, "ours_action", 10) if "ours_action" in summary["methods"] else "–"
        lines.append(f"| {env_id.removeprefix('PhysMani').removesuffix('-v1')} | {summary['seeds']} | {cell(env_id, 'ours', 5)} | "
                     f"{cell(env_id, 'ours', 10)} | {goal:.2f} | {'yes' if at_10[-1] <= goal else 'no'} | {action} | "
                     f"{100 * ours['h0']['traj_err']:.2f} / {100 * ours['h0']['traj_err_max']:.2f} | {ours['ms_per_update']:.0f} |")
    mean = sum(at_10) / len(at_10)
    lines += ["", f"Mean of ours / static at +10 over the {len(at_10)} tasks: {mean:.2f} (goal <= 0.45: {'met' if mean <= 0.45 else 'not met'})."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-ids", nargs="+", default=list(TASKS))
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--ablations", nargs="*", default=list(ABLATIONS), help="names from ABLATIONS (none: skip)")
    parser.add_argument("--ablation-episodes", type=int, default=2, help="the first N of each task's streams")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), help="Table 2's methods")
    parser.add_argument("--no-timing", action="store_true", help="skip the time per update (section 4)")
    parser.add_argument("--timing-frames", type=int, default=12)
    parser.add_argument("--paper-frames", type=int, default=4)
    parser.add_argument("--paper-canonical-iters", type=int, default=350)
    parser.add_argument("--paper-torch", action="store_true", help="also time paper with the torch rasteriser")
    parser.add_argument("--bounds-only", action="store_true", help="write bounds.md (section 5) and stop")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/world_model"))
    args = parser.parse_args()
    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        parser.error(f"unknown method {bad[0]!r}; allowed: {', '.join(METHODS)}")
    bad = [a for a in args.ablations if a not in ABLATIONS]
    if bad:
        parser.error(f"unknown ablation {bad[0]!r}; allowed: {', '.join(map(repr, ABLATIONS))}")

    streams = {env_id: [cached_stream(args.out / "streams", env_id, args.seed + i, args.frames) for i in range(args.episodes)]
               for env_id in tqdm(args.env_ids, desc="streams")}
    base = dict(env_ids=tuple(args.env_ids), episodes=args.episodes, seed=args.seed, frames=args.frames)

    window = world_model_config("small").update.velocity_window
    bound = bounds(streams, window)
    write_text_atomic(args.out / "bounds.md", bounds_table(bound, window))
    if args.bounds_only:
        print(bounds_table(bound, window))
        return

    tasks, per_seed = run(WorldModelEvalSettings(**base, methods=tuple(args.methods)), streams, args.out, "table2", figures=True)
    combined = {"tasks": tasks}
    write_text_atomic(args.out / "wm_eval.json", json.dumps(combined, indent=2))
    write_text_atomic(args.out / "wm_eval.md", report.forecast_table(combined))
    for env_id, summary in tasks.items():
        report.psnr_over_time_png(args.out / env_id / "psnr_over_time.png", summary)

    few = {env_id: s[:args.ablation_episodes] for env_id, s in streams.items()}
    ablation = {name: run(WorldModelEvalSettings(**dict(base, episodes=args.ablation_episodes), methods=("ours", "static"),
                                       overrides=ABLATIONS[name]), few, args.out, f"ablation_{i}")[0]
                for i, name in enumerate(ABLATIONS) if name in args.ablations}
    if ablation:
        write_text_atomic(args.out / "ablation.md", ablation_table(ablation))

    timing = None if args.no_timing else cached_timing(args, streams[args.env_ids[0]][0], tasks)
    lines = [report.forecast_table(combined), "## Against the goals, with the spread over seeds\n", goals_table(tasks, per_seed, bound),
             "## Ablation (ours and static on the same streams)\n"]
    lines.append(ablation_table(ablation) if ablation else "(not run)\n")
    lines += ["## Bounds: forecasts from the true past motion\n", bounds_table(bound, window)]
    lines.append("## Time per update\n")
    lines += timing_lines(timing, args) if timing else ["(not run: --no-timing)", ""]
    write_report(args.out, "world_model", {"timing": timing, "tasks": tasks, "per_seed": per_seed, "ablation": ablation,
                                           "bounds": bound},
                 "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
