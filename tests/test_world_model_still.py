"""Still bodies (``update.hold_still``, ``still_bodies.py``): which ids a frame shows still, on
hand-made depth images whose truth is known by construction (a plane that an occluder crosses, a
box shifted by one pixel, a box hidden and seen again, a camera that moved), and the world model
holding a table that its relocation's ICP slides along itself on the synthetic rigid scene."""

import torch

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.still_bodies import StillBodies
from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err
from synthetic_scene import DT, SYNTHETIC, TARGET_ID, RigidScene

PLANE, BOX, ARM = 5, 7, 9
SIZE = 32


def scene(box=(10, 10), arm=None, box_depth=0.8, cameras=2, moved_camera=False) -> RGBDFrame:
    """A plane at 1 m filling every camera, a 6 px box at ``box_depth`` with its corner at pixel
    ``box`` (None: none), and an 8 px arm at 0.5 m with its corner at ``arm`` (None: none)."""
    depth = torch.ones(cameras, SIZE, SIZE)
    seg = torch.full((cameras, SIZE, SIZE), PLANE)
    for corner, size, d, label in ((box, 6, box_depth, BOX), (arm, 8, 0.5, ARM)):
        if corner is not None:
            r, c = corner
            depth[:, r:r + size, c:c + size], seg[:, r:r + size, c:c + size] = d, label
    viewmats = torch.eye(4).expand(cameras, 4, 4).clone()
    if moved_camera:
        viewmats[-1, 0, 3] = 0.1
    Ks = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]).expand(cameras, 3, 3).clone()
    return RGBDFrame(torch.zeros(cameras, SIZE, SIZE, 3), depth, viewmats, Ks, seg)


def judge(frames):
    bodies = StillBodies(frames[0], {PLANE, BOX, ARM}, tol=0.002, fraction=0.01, min_pixels=16)
    verdicts = []
    for frame in frames[1:]:
        still, moving = bodies.judge(frame)
        bodies.commit(frame, moving)
        verdicts.append((still, moving))
    return verdicts


def test_an_occluder_crossing_a_plane_leaves_it_still_and_a_one_pixel_shift_is_motion():
    frames = [scene(arm=(0, 0)), scene(box=(10, 11), arm=(4, 20)), scene(box=(10, 11), arm=(20, 4))]
    (still, moving), (still2, moving2) = judge(frames)
    assert still == {PLANE} and moving == {BOX, ARM}
    # The box has stopped (its reference is now frame 1); the arm goes on.
    assert still2 == {PLANE, BOX} and moving2 == {ARM}


def test_a_box_that_sinks_in_depth_alone_is_moving():
    (still, moving), = judge([scene(), scene(box_depth=0.797)])
    assert still == {PLANE} and moving == {BOX}
    (still, moving), = judge([scene(), scene(box_depth=0.799)])  # within the 2 mm tolerance
    assert still == {PLANE, BOX}


def test_a_box_moved_while_hidden_is_moving_when_seen_again_and_still_if_it_did_not_move():
    hidden = scene(box=(10, 10), arm=(9, 9))  # the arm covers the box whole
    (_, _), (still, moving) = judge([scene(), hidden, scene(box=(10, 14))])
    assert BOX not in still and BOX in moving
    (first_still, first_moving), (still, _) = judge([scene(), hidden, scene(box=(10, 10))])
    assert BOX not in first_still | first_moving  # unseen: neither
    assert BOX in still


def test_a_camera_that_moved_gives_no_evidence():
    # Camera 1 moved and sees the box elsewhere; camera 0 sees it where it was.
    moved = scene(moved_camera=True)
    moved.depth[1], moved.segmentation[1] = scene(box=(20, 20)).depth[1], scene(box=(20, 20)).segmentation[1]
    (still, moving), = judge([scene(), moved])
    assert BOX in still
    unmoved = scene()
    unmoved.depth[1], unmoved.segmentation[1] = moved.depth[1], moved.segmentation[1]
    (still, moving), = judge([scene(), unmoved])
    assert BOX in moving


def track(settings):
    scene_ = RigidScene(velocity=(0.6, 0.0, 0.0))
    model = WorldModel(world_model_config("small", {**SYNTHETIC, **settings}))
    model.fit_canonical(scene_.frame(0.0))
    table, block = model.gaussians.labels == 0, model.gaussians.labels == TARGET_ID
    truth = BodyAttachment(model.gaussians.means[block], scene_.pose(0.0).expand(int(block.sum()), 7))
    errors = []
    for k in range(1, 9):
        model.update(scene_.frame(k * DT), k * DT)
        errors.append(traj_err(model.gaussians.means[block], truth.at(scene_.pose(k * DT).expand(int(block.sum()), 7))))
    drift = torch.linalg.norm(model.gaussians.means.detach()[table] - model.canonical_means[table], dim=-1)
    return float(drift.mean()), max(errors)


def test_the_table_that_relocation_slides_is_held_and_the_block_still_tracked():
    # The synthetic frames are splatted: the table's depth blends with the block's over a few
    # pixels round it (2.2-2.9% of the table's pixels change by over 2 mm as the block crosses),
    # where the simulator's rasterised depth changes 1 of 44 000 table pixels (Pick Cube).
    held = {"update.hold_still": True, "update.still_fraction": 0.05}
    slid, slid_errors = track({"update.hold_still": False})
    kept, kept_errors = track(held)
    assert slid > 1e-3, slid  # measured: 3.1 mm after 8 updates
    assert kept < 1e-6, kept  # measured: 0 (at the default fraction the table is not held: 3.1 mm)
    # Measured: the block's worst moment 0.65 cm held, 1.02 cm with the table slid.
    assert kept_errors < 0.015, kept_errors


def test_frames_without_segmentation_hold_nothing():
    scene_ = RigidScene(velocity=(0.6, 0.0, 0.0))
    frames = [scene_.frame(k * DT) for k in range(3)]
    for frame in frames:
        frame.segmentation = None
    model = WorldModel(world_model_config("small", SYNTHETIC))
    model.fit_canonical(frames[0])
    before = model.gaussians.means.detach().clone()
    for k in (1, 2):
        assert not model.update(frames[k], k * DT).rolled_back
    assert model.still_bodies is None and not bool(model.held.any())
    assert float(torch.linalg.norm(model.gaussians.means.detach() - before, dim=-1).max()) > 0  # nothing pinned
