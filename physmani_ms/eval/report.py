"""Evaluation results: the summary JSON built from per-episode records, its Markdown table (the
paper's Table 1 layout: success per task and the mean), and the merge of shards.

:func:`best_of_checkpoints` is the paper's protocol over several checkpoints' summaries: per
task, the mean and standard deviation over the ``best`` (3) by mean success of the ``last`` (5).
:func:`paired_comparison` compares two policies' summaries on the seeds both ran: per task and
over all, the difference of their success rates with Newcombe's 95% interval for paired data.

Summary JSON: ``{"settings": {...}, "episodes": [{"env_id", "seed", "success", "steps",
"failure", "decision_steps", "charged_latency_steps", "measured_latency_ms", "planning_s",
"planning_failures", "planned_segments", "late_arrivals", "late_steps", "ik_steps",
"ik_error_mm", "ik_error_deg", "closest_mm", "grasp_miss_mm", "executor_ms_per_step", "wall_s"}
(``closed_loop.py``), plus
``expert_success`` and ``expert_steps`` for the expert ceilings], "success_rate": {env_id:
rate}, "mean_success_rate": rate}``; episodes sorted by env id, then seed. Rates are fractions in
[0, 1].
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from physmani_ms.atomic_io import write_text_atomic


def summarize(settings: dict, episodes: list[dict]) -> dict:
    episodes = sorted(episodes, key=lambda e: (e["env_id"], e["seed"]))
    env_ids = sorted({e["env_id"] for e in episodes})
    rates = {env_id: float(np.mean([e["success"] for e in episodes if e["env_id"] == env_id])) for env_id in env_ids}
    return dict(settings=settings, episodes=episodes, success_rate=rates,
                mean_success_rate=float(np.mean(list(rates.values()))) if rates else 0.0)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval of a success rate of ``successes`` in ``n`` episodes."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def rate_cell(successes: list[bool]) -> str:
    """A success rate in % with its 95% Wilson interval: ``"92.5% [80, 97]"``."""
    low, high = wilson_interval(sum(successes), len(successes))
    return f"{100 * sum(successes) / len(successes):.1f}% [{100 * low:.0f}, {100 * high:.0f}]"


def _rate(eps: list[dict], key: str = "success") -> str:
    return rate_cell([bool(e[key]) for e in eps])


def success_table(summary: dict) -> str:
    """Success per task with its 95% interval (and the expert's own on the same seeds where the
    records carry it), the executor's counts, the failure classes and the IK error."""
    s = summary["settings"]
    episodes = summary["episodes"]
    paired = bool(episodes) and all("expert_success" in e for e in episodes)
    lines = [f"# Closed-loop success: policy `{s['policy']}`, action `{s.get('action', 'keypose')}`, latency "
             f"{s['latency']} ms, query every {s['query_every']} steps", "",
             "| env id | episodes | success [95%] |" + (" expert on the seeds [95%] |" if paired else "")
             + " mean steps | planned segments | late arrivals | planning failures | reach (cm) | failed seeds |",
             "|---|---|---|" + ("---|" if paired else "") + "---|---|---|---|---|---|"]
    for env_id in summary["success_rate"]:
        eps = [e for e in episodes if e["env_id"] == env_id]
        failed = ", ".join(str(e["seed"]) for e in eps if not e["success"]) or "-"
        count = lambda key: sum(e.get(key, 0) for e in eps)  # noqa: E731
        lines.append(f"| {env_id} | {len(eps)} | {_rate(eps)} |" + (f" {_rate(eps, 'expert_success')} |" if paired else "")
                     + f" {np.mean([e['steps'] for e in eps]):.1f} | {count('planned_segments')} "
                     f"| {count('late_arrivals')} | {count('planning_failures')} | {reach_cell(eps)} | {failed} |")
    lines.append(f"| **mean** | {len(episodes)} | **{100 * summary['mean_success_rate']:.1f}%** |"
                 + (f" {100 * np.mean([e['expert_success'] for e in episodes]):.1f}% |" if paired else "")
                 + " | | | | | |")
    failures = {}
    for e in episodes:
        if not e["success"]:
            failures[e["failure"]] = failures.get(e["failure"], 0) + 1
    if failures:
        lines += ["", "Failures: " + ", ".join(f"{why} {n}" for why, n in sorted(failures.items()))]
    if any(e.get("closest_mm") is not None for e in episodes):
        lines += ["", "Reach: the TCP's distance to the body to grasp (`closed_loop.py`), medians: at the first close "
                      "command (episodes that closed), then at the closest approach up to it (all episodes)."]
    tracked = [e for e in episodes if e.get("ik_error_mm")]
    if tracked:
        lines += ["", f"IK steps {sum(e['ik_steps'] for e in tracked)}; commanded TCP against its waypoint: median "
                      f"{np.median([e['ik_error_mm'][0] for e in tracked]):.3f} mm, worst episode's 95th percentile "
                      f"{max(e['ik_error_mm'][1] for e in tracked):.3f} mm, worst "
                      f"{max(e['ik_error_mm'][2] for e in tracked):.3f} mm / "
                      f"{max(e['ik_error_deg'][2] for e in tracked):.3f} deg"]
    timed = [e["executor_ms_per_step"] for e in episodes if e.get("executor_ms_per_step") is not None]
    if timed:
        lines += ["", f"Executor (IK and bookkeeping, planning apart) per env step: median {np.median(timed):.2f} ms, "
                      f"worst episode {max(timed):.2f} ms"]
    return "\n".join(lines)


def reach_cell(episodes: list[dict]) -> str:
    """The episodes' reach to the body to grasp (``closed_loop.py``), medians in cm:
    ``"8.0 (36 closed) / 7.7"`` at the first close command, then at the closest approach; ``-``
    without reach records, and ``none closed`` where no episode closed."""
    closest = [e["closest_mm"] for e in episodes if e.get("closest_mm") is not None]
    if not closest:
        return "-"
    missed = [e["grasp_miss_mm"] for e in episodes if e.get("grasp_miss_mm") is not None]
    at_close = f"{np.median(missed) / 10:.1f} ({len(missed)} closed)" if missed else "none closed"
    return f"{at_close} / {np.median(closest) / 10:.1f}"


def write_summary(summary: dict, json_path: Path) -> None:
    """``json_path`` and the Markdown table beside it (``.md``), atomically."""
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(json_path, json.dumps(summary, indent=2) + "\n")
    write_text_atomic(json_path.with_suffix(".md"), success_table(summary) + "\n")


def load_summary(path: Path) -> dict:
    """An eval summary JSON; a one-line ValueError naming a file that is missing or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{str(path)!r} is not an eval summary JSON ({type(err).__name__})") from None


MERGED_SETTINGS = ("shard", "env_ids", "seeds")
"""Settings in which the summaries :func:`merge_summaries` joins may differ: the shards of one
run, or one policy's runs over other env ids and seeds."""


def merge_summaries(paths: list[Path]) -> dict:
    """One summary from summary JSONs of one policy under the same settings, apart from
    :data:`MERGED_SETTINGS`: the shards of a run, or runs on other env ids or seeds. Each (env id,
    seed) appears once; ``env_ids`` and ``seeds`` are the inputs' joined, each once, in order. A
    one-line ValueError names the file that does not fit."""
    if not paths:
        raise ValueError("no summary files to merge; give the shards' --json files")
    settings, episodes, env_ids, seeds = None, {}, {}, {}
    for path in paths:
        summary = load_summary(path)
        try:
            shard_settings = {k: v for k, v in summary["settings"].items() if k not in MERGED_SETTINGS}
            shard_episodes = summary["episodes"]
        except (KeyError, TypeError) as err:
            raise ValueError(f"{str(path)!r} is not an eval summary JSON ({type(err).__name__})") from None
        if settings is not None and shard_settings != settings:
            raise ValueError(f"{str(path)!r} was evaluated with other settings than {str(paths[0])!r}")
        settings = shard_settings
        env_ids.update(dict.fromkeys(summary["settings"].get("env_ids") or []))
        seeds.update(dict.fromkeys([str(summary["settings"]["seeds"])] if "seeds" in summary["settings"] else []))
        for episode in shard_episodes:
            key = (episode["env_id"], episode["seed"])
            if key in episodes and episodes[key] != episode:
                raise ValueError(f"{str(path)!r} has another result for {key[0]} seed {key[1]}")
            episodes[key] = episode
    if env_ids:
        settings["env_ids"] = list(env_ids)
    if seeds:
        settings["seeds"] = ",".join(seeds)
    return summarize(settings, list(episodes.values()))


def best_of_checkpoints(paths: list[Path], best: int = 3, last: int = 5) -> dict:
    """The summaries of one policy's checkpoints, oldest first: of the ``last`` ones, the
    ``best`` by mean success rate; per task and overall, the mean and (population) standard
    deviation of their success rates. ``{"checkpoints": [...], "chosen": [...], "success_rate":
    {env_id: [mean, std]}, "mean_success_rate": [mean, std]}``."""
    if len(paths) < best:
        raise ValueError(f"{len(paths)} checkpoint summaries; the best {best} of the last {last} needs at least {best}")
    summaries = [json.loads(Path(p).read_text()) for p in paths][-last:]
    kept = [str(p) for p in paths][-last:]
    env_ids = [sorted(s["success_rate"]) for s in summaries]
    if any(ids != env_ids[0] for ids in env_ids):
        raise ValueError("the checkpoint summaries cover different tasks; evaluate each on the same --env-ids")
    order = sorted(range(len(summaries)), key=lambda i: -summaries[i]["mean_success_rate"])[:best]
    chosen = [summaries[i] for i in sorted(order)]
    stats = lambda values: [float(np.mean(values)), float(np.std(values))]  # noqa: E731
    return dict(checkpoints=kept, chosen=[kept[i] for i in sorted(order)],
                success_rate={e: stats([s["success_rate"][e] for s in chosen]) for e in env_ids[0]},
                mean_success_rate=stats([s["mean_success_rate"] for s in chosen]))


def paired_difference_interval(both: int, only_a: int, only_b: int, neither: int,
                               z: float = 1.96) -> tuple[float, float, float]:
    """The difference of two success rates measured on the same episodes, rate A - rate B, with
    its 95% interval: Newcombe's hybrid score interval for paired proportions (Stat. Med. 17:2635,
    1998, method 10, with the phi correction of Altman et al., Statistics with Confidence, 2000,
    ch. 6), from the Wilson limits of both rates and the pairs' phi correlation.
    ``both``, ``only_a``, ``only_b``, ``neither``: the counts of pairs by which policies
    succeeded. Returns ``(difference, low, high)``, fractions in [-1, 1]."""
    n = both + only_a + only_b + neither
    if n == 0:
        return 0.0, -1.0, 1.0
    pa, pb = (both + only_a) / n, (both + only_b) / n
    la, ua = wilson_interval(both + only_a, n, z)
    lb, ub = wilson_interval(both + only_b, n, z)
    spread = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    cross = both * neither - only_a * only_b
    cross = max(0.0, cross - n / 2) if cross > 0 else cross  # Newcombe's correction of a positive phi
    phi = cross / np.sqrt(spread) if spread else 0.0
    below = np.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb) + (ub - pb) ** 2))
    above = np.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb) + (pb - lb) ** 2))
    difference = pa - pb
    return float(difference), float(max(-1.0, difference - below)), float(min(1.0, difference + above))


def paired_comparison(a: dict, b: dict) -> dict:
    """Summaries ``a`` and ``b`` (two policies' ``eval`` summaries) on the (env id, seed) pairs both
    hold: per task and over all of them, ``{"episodes", "a", "b", "both", "only_a", "only_b",
    "neither", "difference", "interval"}`` (rates and the difference A - B as fractions). A
    one-line ValueError when they share no episode."""
    outcome = lambda summary: {(e["env_id"], e["seed"]): bool(e["success"]) for e in summary["episodes"]}  # noqa: E731
    in_a, in_b = outcome(a), outcome(b)
    shared = sorted(set(in_a) & set(in_b))
    if not shared:
        raise ValueError(f"the two summaries share no (env id, seed): {len(in_a)} and {len(in_b)} episodes, "
                         "evaluate both on the same --env-ids and --seeds")

    def compare(keys: list) -> dict:
        pairs = [(in_a[k], in_b[k]) for k in keys]
        counts = dict(both=sum(x and y for x, y in pairs), only_a=sum(x and not y for x, y in pairs),
                      only_b=sum(y and not x for x, y in pairs), neither=sum(not (x or y) for x, y in pairs))
        difference, low, high = paired_difference_interval(**counts)
        return dict(episodes=len(keys), a=(counts["both"] + counts["only_a"]) / len(keys),
                    b=(counts["both"] + counts["only_b"]) / len(keys), **counts, difference=difference,
                    interval=[low, high])

    env_ids = sorted({env_id for env_id, _ in shared})
    return dict(a=a["settings"].get("policy"), b=b["settings"].get("policy"),
                per_task={env_id: compare([k for k in shared if k[0] == env_id]) for env_id in env_ids},
                all=compare(shared))


def paired_table(result: dict) -> str:
    """The Markdown table of :func:`paired_comparison`."""
    lines = [f"# Paired success: A `{result['a']}` against B `{result['b']}`, on the seeds both ran", "",
             "| env id | episodes | A | B | A - B [95%] | only A / only B |", "|---|---|---|---|---|---|"]
    rows = list(result["per_task"].items()) + [("**all**", result["all"])]
    for name, row in rows:
        low, high = row["interval"]
        lines.append(f"| {name} | {row['episodes']} | {100 * row['a']:.1f}% | {100 * row['b']:.1f}% | "
                     f"{100 * row['difference']:+.1f} [{100 * low:+.0f}, {100 * high:+.0f}] | "
                     f"{row['only_a']} / {row['only_b']} |")
    return "\n".join(lines)


def best_of_table(result: dict) -> str:
    lines = [f"# Success, mean +- std over the best {len(result['chosen'])} of the last "
             f"{len(result['checkpoints'])} checkpoints", "", "| env id | success |", "|---|---|"]
    for env_id, (mean, std) in result["success_rate"].items():
        lines.append(f"| {env_id} | {100 * mean:.1f} +- {100 * std:.1f}% |")
    mean, std = result["mean_success_rate"]
    lines.append(f"| **mean** | **{100 * mean:.1f} +- {100 * std:.1f}%** |")
    return "\n".join(lines)
