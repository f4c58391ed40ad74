"""The world model's figures for the issue report, in one run:

1. ``wm-eval`` (Table-2 rows for ours, static, const-vel and freegave-online) on a linear-motion
   task and a rotating task, 3 episodes each, with the default rasteriser (native on CPU);
2. ms per update of ours on one recorded stream, in one process: ``small`` with the native and
   the pure-torch rasteriser, ``small`` native with ``compile=True``, and ``paper`` native (its
   canonical stage shortened to --paper-canonical-iters, which leaves the Gaussian count and so
   the update's cost as they are; ``--paper-torch`` adds the torch path, about 45 min per update
   on 2 cores);
3. freegave-online's time per update over ours', from (1).

    .venv/bin/python benchmarks/world_model.py [--env-ids A B] [--episodes 3] [--frames 24]

Writes ``<out>/<env_id>/wm_eval.{json,md}`` (+ figures) per task and ``<out>/world_model.{json,md}``.
Episodes already finished are reused (see ``wm-eval``), so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.world_model.evaluation import EvalSettings, run_wm_eval
from physmani_ms.world_model.online import WorldModel, preset
from physmani_ms.world_model.report import markdown_table
from physmani_ms.world_model.streams import record_stream


def update_ms(stream, config) -> list[float]:
    """ms of each update of a model with ``config`` over ``stream`` (canonical fit on frame 0)."""
    model = WorldModel(config)
    model.fit_canonical(stream.frames[0])
    times = []
    for k in tqdm(range(1, len(stream.frames)), desc=f"updates ({config.rasterizer or 'default'} rasteriser)",
                  leave=False):
        times.append(model.update(stream.frames[k], k * stream.dt).ms)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiDepositRubbish-v1", "PhysManiInsertPeg-v1"])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--timing-frames", type=int, default=12)
    parser.add_argument("--paper-frames", type=int, default=4)
    parser.add_argument("--paper-canonical-iters", type=int, default=350)
    parser.add_argument("--paper-torch", action="store_true", help="also time paper with the torch rasteriser")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/world_model"))
    args = parser.parse_args()

    summaries = {}
    for env_id in args.env_ids:
        settings = EvalSettings(env_id, episodes=args.episodes, frames=args.frames, preset=args.preset)
        summaries[env_id] = run_wm_eval(settings, args.out / env_id / "wm_eval.json")

    # Updates on one stream per preset, in this process. The first update of each run (where a
    # compiled model compiles) is reported apart and left out of the mean.
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    small = record_stream(args.env_ids[0], 0, args.timing_frames)
    runs = {"small, native": update_ms(small, preset(args.preset, rasterizer="native")),
            "small, torch": update_ms(small, preset(args.preset, rasterizer="torch")),
            "small, native, compile=True": update_ms(small, preset(args.preset, rasterizer="native", compile=True))}
    paper = record_stream(args.env_ids[0], 0, args.paper_frames)
    short = {"canonical_iters": args.paper_canonical_iters, "densify_at": args.paper_canonical_iters * 6 // 7}
    runs["paper, native"] = update_ms(paper, preset("paper", rasterizer="native", **short))
    if args.paper_torch:
        runs["paper, torch"] = update_ms(paper, preset("paper", rasterizer="torch", **short))
    timing = {
        "device": "cuda" if torch.cuda.is_available() else f"cpu ({torch.get_num_threads()} threads)",
        "env_id": args.env_ids[0], "seed": 0, "paper_canonical_iters": args.paper_canonical_iters,
        "runs": {name: {"updates": len(ms) - 1, "ms_per_update": mean(ms[1:]), "first_update_ms": ms[0]}
                 for name, ms in runs.items()},
        "torch_over_native_small": mean(runs["small, torch"][1:]) / mean(runs["small, native"][1:]),
        "freegave_over_ours": {env: s["methods"]["freegave_online"]["ms_per_update"] / s["methods"]["ours"]["ms_per_update"]
                               for env, s in summaries.items()},
    }
    lines = [markdown_table(s) for s in summaries.values()]
    lines.append("## Time per update\n")
    lines.append(f"Device: {timing['device']}; {timing['env_id']} seed 0, one process; `paper` with its canonical stage "
                 f"shortened to {args.paper_canonical_iters} iterations (same Gaussian count).\n")
    lines.append("| preset, rasteriser | updates | ms per update | first update ms |")
    lines.append("|---|---:|---:|---:|")
    for name, run in timing["runs"].items():
        lines.append(f"| {name} | {run['updates']} | {run['ms_per_update']:.0f} | {run['first_update_ms']:.0f} |")
    lines.append("")
    lines.append(f"- torch / native, `small`: {timing['torch_over_native_small']:.2f}")
    for env, ratio in timing["freegave_over_ours"].items():
        lines.append(f"- freegave-online / ours, ms per update, {env}: {ratio:.2f}")
    text = "\n".join(lines) + "\n"
    write_text_atomic(args.out / "world_model.json", json.dumps({"timing": timing, "tasks": summaries}, indent=2))
    write_text_atomic(args.out / "world_model.md", text)
    print(text)


if __name__ == "__main__":
    main()
