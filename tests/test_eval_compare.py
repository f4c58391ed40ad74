"""Paired comparison of two policies' closed-loop success (``physmani-ms eval-compare``): the
interval's exact coverage, computed by enumerating every outcome of a known joint distribution of
paired successes (scipy's multinomial), and the pairing of two summaries' episodes by env id and
seed against counts taken here by hand."""

import json

import numpy as np
import pytest
from scipy.stats import multinomial

from physmani_ms.cli import main
from physmani_ms.eval.report import merge_summaries, paired_comparison, paired_difference_interval


def exact_coverage(n: int, probs: np.ndarray) -> float:
    """P(the interval holds the true difference) over all outcomes of n pairs whose cells (both,
    only A, only B, neither) have the probabilities ``probs``."""
    truth = probs[1] - probs[2]
    covered = 0.0
    for both in range(n + 1):
        for only_a in range(n + 1 - both):
            for only_b in range(n + 1 - both - only_a):
                cells = [both, only_a, only_b, n - both - only_a - only_b]
                _, low, high = paired_difference_interval(*cells)
                if low - 1e-12 <= truth <= high + 1e-12:
                    covered += multinomial.pmf(cells, n, probs)
    return covered


@pytest.mark.parametrize("n", [10, 20])
def test_interval_covers_the_true_difference_95_percent_of_the_time(n):
    """Over 20 random joint distributions, the exact coverage is 0.95 on average and never far
    below."""
    rng = np.random.default_rng(0)
    coverages = [exact_coverage(n, rng.dirichlet(np.ones(4))) for _ in range(20)]
    assert np.mean(coverages) == pytest.approx(0.95, abs=0.012)
    assert min(coverages) > 0.91


def test_interval_holds_the_difference_and_excludes_zero_only_when_it_should():
    difference, low, high = paired_difference_interval(both=0, only_a=10, only_b=0, neither=0)
    assert difference == 1.0 and 0 < low < 1 and high == 1.0
    difference, low, high = paired_difference_interval(both=3, only_a=2, only_b=2, neither=3)
    assert difference == 0.0 and low == pytest.approx(-high) and low < 0
    difference, low, high = paired_difference_interval(both=1, only_a=2, only_b=0, neither=7)
    assert difference == pytest.approx(0.2) and low < 0 < 0.2 < high


def summary(policy: str, outcomes: dict) -> dict:
    episodes = [dict(env_id=env_id, seed=seed, success=ok) for (env_id, seed), ok in outcomes.items()]
    return dict(settings=dict(policy=policy), episodes=episodes)


def test_compare_pairs_episodes_by_env_id_and_seed(tmp_path, capsys):
    rng = np.random.default_rng(1)
    a = {(env_id, seed): bool(rng.random() < 0.6) for env_id in ("A-v1", "B-v1") for seed in range(12)}
    b = {(env_id, seed): bool(rng.random() < 0.3) for env_id in ("A-v1", "B-v1") for seed in range(3, 15)}
    (tmp_path / "a.json").write_text(json.dumps(summary("a.pt", a)))
    (tmp_path / "b.json").write_text(json.dumps(summary("b.pt", b)))
    assert main(["eval-compare", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
                 "--json", str(tmp_path / "ab.json")]) == 0
    result = json.loads((tmp_path / "ab.json").read_text())
    for env_id in ("A-v1", "B-v1"):
        seeds = range(3, 12)  # the seeds both ran
        row = result["per_task"][env_id]
        assert row["episodes"] == 9
        assert row["only_a"] == sum(a[env_id, s] and not b[env_id, s] for s in seeds)
        assert row["only_b"] == sum(b[env_id, s] and not a[env_id, s] for s in seeds)
        assert row["difference"] == pytest.approx(np.mean([a[env_id, s] for s in seeds]) - np.mean([b[env_id, s] for s in seeds]))
    assert result["all"]["episodes"] == 18
    assert result["all"]["both"] + result["all"]["only_a"] == sum(a[k] for k in a if 3 <= k[1] < 12)
    assert "A - B [95%]" in (tmp_path / "ab.md").read_text()


def test_compare_without_shared_seeds_is_one_line(tmp_path, capsys):
    (tmp_path / "a.json").write_text(json.dumps(summary("a.pt", {("A-v1", 0): True})))
    (tmp_path / "b.json").write_text(json.dumps(summary("b.pt", {("A-v1", 1): True})))
    (tmp_path / "bad.json").write_text("{")
    assert main(["eval-compare", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "share no (env id, seed)" in err
    assert main(["eval-compare", str(tmp_path / "a.json"), str(tmp_path / "bad.json"), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "is not an eval summary JSON" in err


def test_one_policys_runs_per_task_merge_into_the_comparison_of_one_run(tmp_path):
    """Per-task summaries of each policy (other env ids and seeds, the same policy), joined by
    ``merge_summaries`` (``eval-merge``), compare as the two summaries holding every episode;
    another policy's summary is refused in one line."""
    rng = np.random.default_rng(2)
    seeds = {"A-v1": range(0, 10), "B-v1": range(5, 15)}
    whole, merged = {}, {}
    for name, p in (("a", 0.5), ("b", 0.3)):
        results = {(env_id, seed): bool(rng.random() < p) for env_id, run in seeds.items() for seed in run}
        whole[name] = summary(f"{name}.pt", results)
        paths = []
        for env_id, run in seeds.items():
            part = summary(f"{name}.pt", {k: v for k, v in results.items() if k[0] == env_id})
            part["settings"].update(env_ids=[env_id], seeds=f"{run.start}-{run.stop - 1}")
            paths.append(tmp_path / f"{name}_{env_id}.json")
            paths[-1].write_text(json.dumps(part))
        merged[name] = merge_summaries(paths)
    assert merged["a"]["settings"] == dict(policy="a.pt", env_ids=["A-v1", "B-v1"], seeds="0-9,5-14")
    assert paired_comparison(merged["a"], merged["b"]) == paired_comparison(whole["a"], whole["b"])
    with pytest.raises(ValueError, match="was evaluated with other settings than") as err:
        merge_summaries([tmp_path / "a_A-v1.json", tmp_path / "b_B-v1.json"])
    assert "\n" not in str(err.value)
