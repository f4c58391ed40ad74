"""Demos per hour: state-mode collection (what ``physmani-ms collect`` does), the same plus
rendering its observations by replay at each ``--frames`` choice (what each costs to render per
demo, and its ``observations.h5`` size), and rendered collection (the expert acting in an
``rgb+depth+segmentation`` env, every step rendered), on the same seeds in one process. With
``--full-set`` it also collects a whole 160-episode set with the default frames
(``every:10``) and reports its size on disk.

    .venv/bin/python benchmarks/demo_collection.py [--env-id PhysManiPickCube-v1] [--episodes 5]
        [--frames keyposes every:10] [--full-set]

Writes demo_collection.json and demo_collection.md under --out (default outputs/bench).
Absolute rates belong to the machine they were measured on; compare the ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import physmani_ms  # noqa: F401
from physmani_ms.data.collect import collect
from physmani_ms.data.dataset import validate_task
from physmani_ms.data.observations import DEFAULT_FRAMES, OBS_MODE, replay_observations
from physmani_ms.experts import expert_for
from physmani_ms.tasks.envs import make_task_env

from bench_report import machine, write_report


def rendered_collection(env_id: str, seeds: list[int]) -> tuple[float, int]:
    """Seconds and successes of the expert acting in a rendering env (observations every step)."""
    start, successes = time.perf_counter(), 0
    for seed in seeds:
        env = make_task_env(env_id, obs_mode=OBS_MODE)
        env.reset(seed=seed)
        successes += expert_for(env_id)(env).run().success
        env.close()
    return time.perf_counter() - start, successes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="PhysManiPickCube-v1")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--frames", nargs="+", default=["keyposes", DEFAULT_FRAMES])
    parser.add_argument("--full-set", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        task_dir = collect(args.env_id, args.episodes, Path(tmp), observations=None)
        state_s = time.perf_counter() - start
        attempts = json.loads((task_dir / "attempts.json").read_text())
        seeds = sorted(map(int, attempts))
        rows["state mode"] = dict(seconds=state_s, demos=args.episodes)
        for frames in args.frames:
            start = time.perf_counter()
            replay_observations(task_dir, frames)
            replay_s = time.perf_counter() - start
            summary = validate_task(task_dir)
            rows[f"state mode + replay of {frames}"] = dict(
                seconds=state_s + replay_s, demos=args.episodes, render_s_per_demo=replay_s / args.episodes,
                frames_per_demo=summary.observation_frames / args.episodes,
                observations_mb_per_demo=(task_dir / "observations.h5").stat().st_size / 1e6 / args.episodes)
    rendered_s, rendered_ok = rendered_collection(args.env_id, seeds)
    rows["rendered (every step)"] = dict(seconds=rendered_s, demos=rendered_ok)
    for row in rows.values():
        row["demos_per_hour"] = 3600 * row["demos"] / row["seconds"]
    base = rows["rendered (every step)"]["demos_per_hour"]

    where = machine()
    lines = [f"# Demo collection rate, {args.env_id}, seeds {seeds[0]}-{seeds[-1]} ({where})", "",
             "| collection | demos | seconds | demos / hour | x rendered | frames / demo | render s / demo "
             "| observations MB / demo |", "|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        extra = (f"{row['frames_per_demo']:.1f} | {row['render_s_per_demo']:.2f} | {row['observations_mb_per_demo']:.2f}"
                 if "frames_per_demo" in row else "| |")
        lines.append(f"| {name} | {row['demos']} | {row['seconds']:.1f} | {row['demos_per_hour']:.0f} "
                     f"| {row['demos_per_hour'] / base:.1f} | {extra} |")
    result = dict(env_id=args.env_id, seeds=seeds, machine=where, rows=rows)
    if args.full_set:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            summary = validate_task(collect(args.env_id, 160, Path(tmp), observations=DEFAULT_FRAMES))
            full_s = time.perf_counter() - start
        result["full_set"] = dict(seconds=full_s, keyposes=summary.keyposes, frames=summary.observation_frames,
                                  bytes=summary.bytes_on_disk)
        lines += ["", f"Full set: 160 episodes, {summary.keyposes} keyposes, {summary.observation_frames} {DEFAULT_FRAMES} "
                      f"observation frames, {summary.bytes_on_disk / 1e6:.1f} MB on disk (shards excluded), "
                      f"collected and rendered in {full_s / 60:.1f} min."]
    write_report(args.out, "demo_collection", result, "\n".join(lines))


if __name__ == "__main__":
    main()
