"""Relocation (``relocate_error``): a block moving 3 cm a frame on the synthetic rigid scene, faster
than one update's f_vel follows, has its Gaussians moved back onto its points after every update
where they have fallen more than ``relocate_error`` behind; the moved state is what the model
commits as its present (the history term's track), and f_vel, refitted to that track, holds the
block's velocity; a turning bar is turned back onto its points (``relocate_rotation``); a block
a few mm behind is moved only when that lag is over ``relocate_error``; with ``offset_points``
the canonical fit's own offset from the points is not taken for a lag, and turns with its body.
Truth: the scene's closed-form block pose (tests/synthetic_scene.py), against a model with
relocation off, or in translation only, on the same frames."""

import copy

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.config_overrides import apply_overrides
from physmani_ms.world_model_eval.ground_truth import BodyAttachment, track_err, traj_err
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.recovery import icp_sample
from physmani_ms.world_model.velocity_field import velocity
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene

UPDATES = 8


@pytest.fixture(scope="module")
def scene():
    return RigidScene(velocity=(0.6, 0.0, 0.0))


def track(scene, settings=None):
    model = WorldModel(world_model_config("small", {**SYNTHETIC, **(settings or {})}))
    model.fit_canonical(scene.frame(0.0))
    target = model.gaussians.labels == TARGET_ID
    n = int(target.sum())
    truth = BodyAttachment(model.gaussians.means[target], scene.pose(0.0).expand(n, 7))
    reports, errors = [], []
    for k in range(1, UPDATES + 1):
        reports.append(model.update(scene.frame(k * DT), k * DT))
        errors.append(traj_err(model.gaussians.means[target], truth.at(scene.pose(k * DT).expand(n, 7))))
        assert torch.equal(model.history[-1].means, model.gaussians.means.detach())  # the committed present
    g, V = model.velocity_components()
    return model, reports, errors, velocity(V[target], g[target]).mean(0)


def test_relocation_keeps_a_fast_block_on_its_points(scene):
    model, reports, errors, v = track(scene)
    _, held_reports, held_errors, _ = track(scene, {"recovery.relocate_error": 0.0})
    assert not any(r.relocated for r in held_reports)
    # At 1 mm the table (id 0), whose view the block changes as it crosses it, is relocated too.
    assert all(set(r.relocated) <= {0, TARGET_ID} and not r.collapsed for r in reports)
    assert sum(TARGET_ID in r.relocated for r in reports) >= 2
    assert model.relocations == sum(len(r.relocated) for r in reports)
    # Measured: 0.6-1.2 cm after each update with the default (0.3-1.0 cm without the points
    # offset: the block crosses 24 cm of the cameras' views in 8 frames, so its canonical offset
    # does not hold; 5 mm without the offset, 0.4-0.8 cm), 1.8-4.8 cm without relocation.
    assert max(errors) < 0.015, errors
    assert sum(errors) < 0.5 * sum(held_errors), (errors, held_errors)
    # f_vel's velocity after 8 updates: measured 0.40 / 0.62 / 0.58 / 0.61 m/s along x with the
    # model's seeds 0-3 (T = 8: 0.48 / 0.65 / 0.56 / 0.58; rounding-level changes to the update
    # move it as much as the seed does). A field collapsed onto its static slot gives 0.
    assert abs(float(v[0]) - 0.6) < 0.25 and float(v[1:].norm()) < 0.1, v


TURN = 0.4  # rad in one frame interval: 8 rad/s


def fitted(scene, settings=None):
    """The model (``settings`` over the preset) fitted to the scene's first frame, the per-point
    closed-form truth of its target's Gaussians one frame interval later, and the points seen then."""
    model = WorldModel(world_model_config("small", {**SYNTHETIC, **(settings or {})}))
    model.fit_canonical(scene.frame(0.0))
    rows = model.gaussians.labels == TARGET_ID
    n = int(rows.sum())
    truth = BodyAttachment(model.gaussians.means[rows], scene.pose(0.0).expand(n, 7)).at(scene.pose(DT).expand(n, 7))
    return model, rows, truth, model.seen_points(scene.frame(DT))


@pytest.fixture(scope="module")
def bar():
    """A 20 cm bar turned by TURN about its vertical axis in one frame interval, at 96 px."""
    return fitted(RigidScene(velocity=(0.0, 0.0, 0.0), yaw_rate=TURN / DT, half_size=(0.1, 0.02, 0.02), size=96))


@pytest.fixture(scope="module")
def creeping():
    """A block that moves 3 mm in one frame interval (6 cm/s), at 96 px, its canonical Gaussians
    registered onto their points: this scene's photometric fit leaves them 3-5 mm off (the ICP
    moves a still block that far), which would hide a lag of 3 mm."""
    return fitted(RigidScene(velocity=(0.06, 0.0, 0.0), size=96), {"canonical.register": True, "canonical.offset_points": False})


def relocate(case, settings=None):
    """The target's Gaussians of a :func:`fitted` ``case`` before and after recover_lost with
    ``settings`` over the model's, the ids relocated, and the rotation (scipy's least-squares
    fit) that carried its means."""
    model, rows, _, seen = case
    moved = copy.deepcopy(model)
    moved.config = apply_overrides(model.config, settings or {})
    _, relocated = moved.recover_lost(seen)
    before = model.gaussians.means[rows].detach(), model.gaussians.quats[rows].detach()
    after = moved.gaussians.means[rows].detach(), moved.gaussians.quats[rows].detach()
    carried, _ = Rotation.align_vectors((after[0] - after[0].mean(0)).double().numpy(),
                                        (before[0] - before[0].mean(0)).double().numpy())
    return before, after, relocated, carried


def test_relocation_turns_a_turning_bar_back_onto_its_points(bar):
    """With a turn cap above the bar's 8 rad/s, the rigid ICP (relocate_rotation) carries its
    Gaussians most of the way to their true positions, turning their rotations with them;
    relocation in translation only cannot, since the bar's centre has not moved. Measured at
    96 px: 3.2 cm before, 1.5 cm after the rigid ICP, 3.2 cm after the translation-only one."""
    truth = bar[2]
    before, after, relocated, carried = relocate(bar, {"recovery.relocate_rotation": True, "recovery.max_spin": 20.0})
    _, slid, _, _ = relocate(bar, {"recovery.relocate_rotation": False, "recovery.max_spin": 20.0})
    initial, error, slid_error = track_err(before[0], truth), track_err(after[0], truth), track_err(slid[0], truth)
    assert relocated == [TARGET_ID]
    assert error < 0.6 * initial and slid_error > 0.9 * initial, (initial, error, slid_error)
    # Each Gaussian's rotation has turned by the one rotation that carried the means.
    turned = Rotation.from_quat(after[1][:, [1, 2, 3, 0]].double().numpy()) * Rotation.from_quat(before[1][:, [1, 2, 3, 0]].double().numpy()).inv()
    assert np.all((turned * carried.inv()).magnitude() < 1e-3)
    assert 0.3 * TURN < carried.magnitude() < 1.2 * TURN


def test_the_icp_turns_a_body_at_most_max_spin_per_frame_interval(bar):
    """The default cap, 2 rad/s, allows 0.1 rad per 50 ms update: the ICP, which turns the bar by
    more than that without it (above), turns it by exactly the cap with it."""
    model = bar[0]
    cap = model.config.recovery.max_spin * model.config.frame_dt
    assert cap < 0.3 * TURN
    _, _, _, carried = relocate(bar)
    assert carried.magnitude() == pytest.approx(cap, abs=2e-3)


def test_relocate_error_is_the_lag_that_relocation_takes_out(creeping):
    """A body left 3 mm behind its points is moved onto them with ``recovery.relocate_error`` = 1 mm (the
    default) and left where it is with 5 mm. Measured: 3.0 mm before,
    1.1 mm after."""
    truth = creeping[2]
    before, after, relocated, _ = relocate(creeping, {"recovery.relocate_error": 0.001})
    _, kept, kept_relocated, _ = relocate(creeping, {"recovery.relocate_error": 0.005})
    initial, error = traj_err(before[0], truth), traj_err(after[0], truth)
    assert relocated == [TARGET_ID] and kept_relocated == []
    assert torch.equal(kept[0], before[0])
    assert 0.0025 < initial < 0.0035 and error < 0.4 * initial, (initial, error)


@pytest.fixture(scope="module")
def still():
    """A block that does not move, at 96 px: this scene's photometric fit leaves its Gaussians
    3-5 mm off its points (as in ``creeping``)."""
    scene = RigidScene(velocity=(0.0, 0.0, 0.0), size=96)
    return fitted(scene, {"canonical.offset_points": False}), fitted(scene, {"canonical.offset_points": True})


def test_offset_points_keep_a_still_bodys_centre_where_the_fit_put_it(still):
    """The ICP onto raw points moves a still block by the canonical fit's offset, which a 1 mm
    threshold takes for a lag; with ``offset_points`` the points are moved back by the offset
    measured at the canonical frame, and the block's centre stays put (the ICP may still turn
    it within the turn cap: a cube's points leave its turns loosely held). Measured: the centre
    3.8 mm off against 0.8 mm."""
    raw, offset = still
    truth = raw[2]  # the block has not moved: the truth is where its Gaussians are
    before, moved, relocated, _ = relocate(raw, {"recovery.relocate_error": 0.001})
    _, kept, _, _ = relocate(offset, {"recovery.relocate_error": 0.001})
    assert traj_err(before[0], truth) < 1e-6
    assert TARGET_ID in relocated and traj_err(moved[0], truth) > 0.002
    assert traj_err(kept[0], offset[2]) < 0.3 * traj_err(moved[0], truth)
    assert float(offset[0].point_offsets[TARGET_ID].norm()) > 0.002


def test_offset_points_turn_with_their_body(still):
    """The offset sits in the body: once the block's Gaussians have turned by 90 deg about the
    x axis through their centre, its points are moved back by the canonical offset turned the
    same way (scipy's rotation), and the table's, which has not turned, by its own as it was."""
    model = copy.deepcopy(still[1][0])
    rows = model.gaussians.labels == TARGET_ID
    turn = Rotation.from_euler("x", 90, degrees=True)
    with torch.no_grad():
        means = model.gaussians.means[rows]
        centre = means.mean(0)
        model.gaussians.means[rows] = torch.from_numpy(turn.apply((means - centre).double().numpy())).float() + centre
    frame = RigidScene(velocity=(0.0, 0.0, 0.0), size=96).frame(DT)
    raw = copy.deepcopy(model)
    raw.point_offsets = {}
    (points, _, labels), (moved, _, _) = raw.seen_points(frame), model.seen_points(frame)
    offset, table_offset = (model.point_offsets[i].double().numpy() for i in (TARGET_ID, 0))
    expected = turn.apply(offset)
    assert np.linalg.norm(expected - offset) > 0.002  # the turn changes the offset: the check can fail
    shift = (points - moved).double().numpy()
    assert np.abs(shift[(labels == TARGET_ID).numpy()] - expected).max() < 1e-4
    assert np.abs(shift[(labels == 0).numpy()] - table_offset).max() < 1e-5


def test_offset_points_leave_a_lag_to_be_taken_out():
    """With the offset taken out of the points instead of the Gaussians moved onto them
    (``creeping`` is registered), a block 3 mm behind is still moved onto where it should be
    at 1 mm: the offset hides no lag. Measured: 3.0 mm before, 1.0 mm after."""
    case = fitted(RigidScene(velocity=(0.06, 0.0, 0.0), size=96), {"canonical.offset_points": True})
    truth = case[2]
    before, after, relocated, _ = relocate(case, {"recovery.relocate_error": 0.001})
    initial, error = traj_err(before[0], truth), traj_err(after[0], truth)
    assert relocated == [TARGET_ID]
    assert 0.0025 < initial < 0.0035 and error < 0.4 * initial, (initial, error)


def test_the_icp_on_a_sample_of_each_ids_points_still_relocates_the_lagging_block(creeping):
    """``recovery.icp_points``: each id's points cut to at most that many, evenly spaced in pixel
    order (a small id keeps all of them), and the creeping block relocated from 256 of its points
    as from all of them."""
    points, colours, labels = creeping[3]
    sampled = icp_sample(creeping[3], 256)
    for label in labels.unique().tolist():
        mine = (labels == label).nonzero()[:, 0].numpy()
        expected = mine if len(mine) <= 256 else mine[np.round(np.linspace(0, len(mine) - 1, 256)).astype(int)]
        np.testing.assert_array_equal(sampled[0][sampled[2] == label].numpy(), points.numpy()[expected])
    assert len(sampled[0]) < len(points) and icp_sample(creeping[3], 0) is creeping[3]
    _, whole, relocated_whole, _ = relocate(creeping, {"recovery.relocate_error": 0.001})
    _, cut, relocated_cut, _ = relocate(creeping, {"recovery.relocate_error": 0.001, "recovery.icp_points": 256})
    assert TARGET_ID in relocated_whole and TARGET_ID in relocated_cut
    assert float((cut[0].mean(0) - whole[0].mean(0)).norm()) < 0.001


def test_the_refit_after_a_move_takes_refit_iters_steps_of_f_vel(creeping):
    """After a relocation, f_vel is refitted to the history in ``recovery.refit_iters`` steps
    (default: T = ``update.velocity_iters``); none with 0, and then f_vel is as it was."""
    model = creeping[0]
    for steps, expected in ((None, model.config.update.velocity_iters), (0, 0), (2, 2)):
        moved = copy.deepcopy(model)
        moved.config = apply_overrides(model.config, {"recovery.relocate_error": 0.001, "recovery.refit_iters": steps})
        moved.history = [moved.current()._replace(time=-DT), moved.current()]  # a track to refit to
        calls = []
        step = moved._velocity_optimizer.step
        moved._velocity_optimizer.step = lambda *a, **k: (calls.append(1), step(*a, **k))[1]
        _, relocated = moved.recover_lost(creeping[3])
        assert TARGET_ID in relocated and len(calls) == expected, (steps, len(calls))
        same = all(torch.equal(a, b) for a, b in zip(moved.field.state_dict().values(), model.field.state_dict().values()))
        assert same == (expected == 0)
