"""A collapse of f_code onto the static slot, forced on the synthetic rigid scene, is detected
once the block has moved collapse_error off its Gaussians, counted, and recovered from: the block's
Gaussians are back on it and follow it afterwards, where a model that does not recover stays
behind by the whole motion. Relocation is on (the default): it never moves an id on the static slot, so it does
not hide the collapse. Truth: the scene's closed-form block pose (tests/synthetic_scene.py)."""

import pytest
import torch

from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene

UPDATES = 8


@pytest.fixture(scope="module")
def scene():
    return RigidScene(velocity=(0.3, 0.0, 0.0))


def force_collapse(model: WorldModel) -> None:
    """Saturate the static slot: the block's label row (label codes) or f_code's output bias."""
    with torch.no_grad():
        if model.label_codes is not None:
            row = model.label_codes.index[model.gaussians.labels == TARGET_ID][0]
            model.label_codes.logits[row, -1] = 30.0
        else:
            model.field.code_head[-1].bias[-1] += 30.0


def run(scene, settings: dict, recover: bool):
    # Held: no recovery, and no relocation, which would move the block back onto its points.
    cfg = world_model_config("small", {**SYNTHETIC, **settings, **({} if recover else {"recovery.collapse_static": 2.0, "recovery.relocate_error": 0.0})})
    model = WorldModel(cfg)
    model.fit_canonical(scene.frame(0.0))
    force_collapse(model)
    target = model.gaussians.labels == TARGET_ID
    truth = BodyAttachment(model.gaussians.means[target], scene.pose(0.0).expand(int(target.sum()), 7))
    reports = [model.update(scene.frame(k * DT), k * DT) for k in range(1, UPDATES + 1)]
    static = float(model.codes().detach()[target, -1].mean())
    error = traj_err(model.gaussians.means[target], truth.at(scene.pose(UPDATES * DT).expand(int(target.sum()), 7)))
    return model, reports, static, error


@pytest.mark.parametrize("label_codes", [True, False], ids=["label codes", "f_code alone"])
def test_a_forced_collapse_is_detected_counted_and_recovered(scene, label_codes):
    model, reports, static, error = run(scene, {"update.label_codes": label_codes}, recover=True)
    # The ICP's move sees the block's shift once it is over collapse_error (5 mm; the block moves
    # 1.5 cm a frame): measured at the first update.
    detected = [k for k, r in enumerate(reports, start=1) if r.collapsed]
    assert detected and detected[0] <= 2, detected
    assert all(r.collapsed in ([], [TARGET_ID]) for r in reports)
    assert model.collapses == sum(len(r.collapsed) for r in reports) >= 1
    assert static < 0.9  # the static slot no longer holds the block
    _, held_reports, held_static, held_error = run(scene, {"update.label_codes": label_codes}, recover=False)
    assert not any(r.collapsed for r in held_reports) and held_static > 0.99
    moved = 0.3 * UPDATES * DT  # 12 cm
    assert held_error > 0.8 * moved  # unrecovered, the block's Gaussians stay where they were
    assert error < 0.3 * moved, (error, held_error)


def test_a_recovered_collapse_keeps_the_track(scene):
    # Right after the recovery, the block's track over the kept history has the catch-up in it,
    # so its track forecast carries it on at about the scene's closed-form 0.3 m/s along x (an
    # emptied history would leave no track: every id is held still).
    model = WorldModel(world_model_config("small", SYNTHETIC))
    model.fit_canonical(scene.frame(0.0))
    force_collapse(model)
    for k in range(1, 4):
        if model.update(scene.frame(k * DT), k * DT).collapsed:
            break
    assert model.collapses == 1 and len(model.history) == k + 1
    _, velocity = model.track_twists()[TARGET_ID]
    assert 0.15 < float(velocity[0]) < 0.45 and abs(float(velocity[1])) < 0.05, velocity
