"""The online world model on a scene with a known rigid motion (tests/synthetic_scene.py), its
rollback on divergence, its fixed Gaussian count, and the compiled step against the eager one."""

import math

import numpy as np
import pytest
import torch

from physmani_ms.world_model_eval.freegave import FreeGaveOnline
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.velocity_field import velocity
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene


@pytest.fixture(scope="module")
def scene():
    return RigidScene(velocity=(0.3, 0.0, 0.0))


def _stream(model, scene, updates: int):
    model.fit_canonical(scene.frame(0.0))
    reports = [model.update(scene.frame(k * DT), k * DT) for k in range(1, updates + 1)]
    return model.gaussians.labels == TARGET_ID, reports


SEEDS = range(5)


@pytest.fixture(scope="module")
def translated(scene):
    """Models of seeds 0-4, each after 6 frames of the block moving at 0.3 m/s, with its target
    rows and update reports; on one thread, since multi-threaded CPU reductions make the online
    fit differ from run to run and one thread makes a seeded run reproducible."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runs = []
        for seed in SEEDS:
            model = WorldModel(world_model_config("small", {**SYNTHETIC, "seed": seed}))
            runs.append((model, *_stream(model, scene, updates=6)))
    finally:
        torch.set_num_threads(threads)
    return runs


@pytest.mark.parametrize("forecast", [None, "field"], ids=["default (track)", "field"])
def test_forecast_of_a_translating_block_beats_holding_it_still(scene, translated, forecast):
    """After 6 frames of a block moving at 0.3 m/s, the +10-step (0.5 s) forecast of its centre,
    by the default forecast (the block's own track) and by f_vel (the paper's), must be within
    half of static's error, in the median over seeds 0-4. Static's error is the whole 15 cm the
    block moves (plus the current lag); the margin asks the forecast to have recovered at least
    half of that displacement, leaving room for what 6 frames of T = 7 iterations at 48 px cannot
    pin down (the canonical fit's ~1 cm offset of the target Gaussians, the remaining velocity
    error). f_vel's forecast varies with the seed: its ratio was 0.17-0.50 and 0.22-0.71 over seeds 0-5
    with two earlier versions of the model (two of six seeds over 0.5 with each; the track's
    0.13-0.22 with both; docs/world_model/experiments.md), so one seed cannot tell a regression from the spread. A
    collapse of f_vel onto its static slot (see the README) in most seeds would fail it."""
    ratios, speeds = [], []
    for model, target, reports in translated:
        assert not any(r.rolled_back for r in reports)
        t = model.time
        future = model.predict(10, velocity=forecast)
        assert future[-1].time == pytest.approx(t + 10 * DT)
        ours = float(torch.linalg.norm(future[-1].means[target].mean(0) - scene.centre(t + 10 * DT)))
        static = float(torch.linalg.norm(model.current().means[target].mean(0) - scene.centre(t + 10 * DT)))
        assert static > 0.12
        ratios.append(ours / static)
        # The velocity components of the target Gaussians carry the motion along +x.
        g, V = model.velocity_components()
        speeds.append(float(velocity(V[target], g[target]).mean(0)[0]))
    assert float(np.median(ratios)) < 0.5, ratios
    assert float(np.median(speeds)) > 0.15, speeds


def test_gaussian_count_is_fixed_after_the_canonical_stage(scene):
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "canonical.iters": 10, "canonical.densify_at": 5}))
    model.fit_canonical(scene.frame(0.0))
    assert len(model.gaussians) == SYNTHETIC["canonical.densify_to"]
    shapes = [p.shape for p in model.gaussians.parameters()]
    for k in (1, 2):
        model.update(scene.frame(k * DT), k * DT)
        assert [p.shape for p in model.gaussians.parameters()] == shapes


@pytest.mark.parametrize("cls", [WorldModel, FreeGaveOnline])
def test_a_diverging_update_rolls_back_to_the_last_good_state(scene, cls):
    model = cls(world_model_config("small", {**SYNTHETIC, "canonical.iters": 10, "canonical.densify_at": 5}))
    model.fit_canonical(scene.frame(0.0))
    assert not model.update(scene.frame(DT), DT).rolled_back
    before = {k: v.clone() for k, v in model.gaussians.state_dict().items()}
    field_before = {k: v.clone() for k, v in model.field.state_dict().items()}
    bad = scene.frame(2 * DT)
    bad.rgb[0, 5, 5] = math.nan
    report = model.update(bad, 2 * DT)
    assert report.rolled_back and "non-finite" in report.reason
    assert model.rollbacks == 1 and model.time == pytest.approx(DT)
    for k, v in model.gaussians.state_dict().items():
        assert torch.equal(v, before[k]), k
    for k, v in model.field.state_dict().items():
        assert torch.equal(v, field_before[k]), k
    # The stream goes on from the restored state.
    good = model.update(scene.frame(3 * DT), 3 * DT)
    assert not good.rolled_back and math.isfinite(good.last_loss)


def test_an_update_that_moves_gaussians_faster_than_max_speed_rolls_back(scene):
    """The block jumps 0.6 m in one frame and a strong point term pulls its Gaussians after it:
    with max_speed = 0.05 m/s (2.5 mm in the interval) the update is rolled back and nothing has
    moved; with a bound it cannot reach, the same update is kept and the Gaussians did move."""
    settings = {**SYNTHETIC, "canonical.iters": 10, "canonical.densify_at": 5, "update.divergence_factor": 1e9, "update.lambda_points": 300.0}
    far = RigidScene(velocity=(12.0, 0.0, 0.0))
    for max_speed, rolled_back in [(0.05, True), (1e3, False)]:
        model = WorldModel(world_model_config("small", {**settings, "update.max_speed": max_speed}))
        model.fit_canonical(scene.frame(0.0))
        before = model.gaussians.means.detach().clone()
        report = model.update(far.frame(DT), DT)
        moved = float((model.gaussians.means.detach() - before).norm(dim=-1).max())
        assert report.rolled_back == rolled_back, (max_speed, report.reason)
        if rolled_back:
            assert "max_speed=0.05" in report.reason and moved == 0.0
        else:
            assert moved > 0.05 * DT


def test_update_needs_a_canonical_fit_and_a_later_time(scene):
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "canonical.iters": 2, "canonical.densify_at": 1}))
    with pytest.raises(RuntimeError, match="fit_canonical"):
        model.update(scene.frame(DT), DT)
    model.fit_canonical(scene.frame(0.0))
    with pytest.raises(ValueError, match="must be later"):
        model.update(scene.frame(0.0), 0.0)


def test_unknown_preset_is_one_clear_line():
    with pytest.raises(ValueError, match=r"unknown world-model preset 'huge'; allowed: small, paper"):
        world_model_config("huge")


def test_paper_preset_has_the_papers_numbers():
    cfg = world_model_config("paper")
    canonical = cfg.canonical
    assert (canonical.num_gaussians, canonical.densify_to, canonical.iters, canonical.densify_at) == (25_000, 30_000, 3500, 3000)
    assert (cfg.update.velocity_iters, cfg.update.refine_iters, canonical.init_scale, cfg.image_size) == (50, 7, 0.04, None)
    assert cfg.velocity.num_codes == 16 and 3 + 6 * cfg.velocity.position_freqs == 51
