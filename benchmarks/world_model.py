"""The world model's figures for the issue report, in one run:

1. ``wm-eval`` (Table-2 rows for ours, static, const-vel and freegave-online) on a linear-motion
   task and a rotating task, 3 episodes each;
2. ms per update of ours, eager versus ``compile=True``, on the same recorded stream;
3. freegave-online's time per update over ours', from (1).

    .venv/bin/python benchmarks/world_model.py [--env-ids A B] [--episodes 3] [--frames 24]

Writes ``<out>/<env_id>/wm_eval.{json,md}`` (+ figures) per task and ``<out>/world_model.{json,md}``.
Episodes already finished are reused (see ``wm-eval``), so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.world_model.evaluation import EvalSettings, run_wm_eval
from physmani_ms.world_model.online import WorldModel, preset
from physmani_ms.world_model.report import markdown_table
from physmani_ms.world_model.streams import record_stream


def update_ms(env_id: str, seed: int, frames: int, preset_name: str, compile: bool) -> list[float]:
    stream = record_stream(env_id, seed, frames)
    model = WorldModel(preset(preset_name, compile=compile))
    model.fit_canonical(stream.frames[0])
    times = []
    for k in range(1, len(stream.frames)):
        start = time.perf_counter()
        model.update(stream.frames[k], k * stream.dt)
        times.append(1000 * (time.perf_counter() - start))
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-ids", nargs="+", default=["PhysManiDepositRubbish-v1", "PhysManiInsertPeg-v1"])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--compile-frames", type=int, default=12)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/world_model"))
    args = parser.parse_args()

    summaries = {}
    for env_id in args.env_ids:
        settings = EvalSettings(env_id, episodes=args.episodes, frames=args.frames, preset=args.preset)
        summaries[env_id] = run_wm_eval(settings, args.out / env_id / "wm_eval.json")

    # Eager and compiled updates on one stream; the first update of each (where compilation
    # happens) is reported apart and left out of the mean.
    eager = update_ms(args.env_ids[0], 0, args.compile_frames, args.preset, compile=False)
    compiled = update_ms(args.env_ids[0], 0, args.compile_frames, args.preset, compile=True)
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    timing = {
        "device": "cuda" if torch.cuda.is_available() else f"cpu ({torch.get_num_threads()} threads)",
        "env_id": args.env_ids[0], "updates": len(eager) - 1,
        "eager_ms": mean(eager[1:]), "compiled_ms": mean(compiled[1:]), "compiled_first_update_ms": compiled[0],
        "eager_over_compiled": mean(eager[1:]) / mean(compiled[1:]),
        "freegave_over_ours": {env: s["methods"]["freegave_online"]["ms_per_update"] / s["methods"]["ours"]["ms_per_update"]
                               for env, s in summaries.items()},
    }
    write_text_atomic(args.out / "world_model.json", json.dumps({"timing": timing, "tasks": summaries}, indent=2))
    lines = [markdown_table(s) for s in summaries.values()]
    lines.append("## Time per update\n")
    lines.append(f"Device: {timing['device']}; {timing['updates']} updates of {timing['env_id']} seed 0 in one process.\n")
    lines.append(f"- eager: {timing['eager_ms']:.0f} ms; compiled: {timing['compiled_ms']:.0f} ms "
                 f"(eager / compiled = {timing['eager_over_compiled']:.2f}; first compiled update "
                 f"{timing['compiled_first_update_ms'] / 1000:.1f} s, compilation included)")
    for env, ratio in timing["freegave_over_ours"].items():
        lines.append(f"- freegave-online / ours, ms per update, {env}: {ratio:.2f}")
    text = "\n".join(lines) + "\n"
    write_text_atomic(args.out / "world_model.md", text)
    print(text)


if __name__ == "__main__":
    main()
