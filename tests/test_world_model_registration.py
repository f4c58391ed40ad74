"""The canonical registration (``canonical.register``): after the canonical stage, each id's
Gaussians sit where an ICP onto frame 0's points leaves them, so that a later ICP does not take
the photometric fit's offset out as a motion. Reference: a brute-force ICP written here (all-pairs
nearest Gaussian, scipy's least-squares rotation), run from the fitted Gaussians; and
``native_points``: the points come from the frame at its own resolution."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import SYNTHETIC, TARGET_ID, RigidScene


def icp_shift(gaussians: np.ndarray, points: np.ndarray, steps: int = 10) -> float:
    """How far (m) a point-to-nearest-Gaussian rigid ICP moves the centroid of ``gaussians`` [N, 3]
    onto ``points`` [M, 3]."""
    moved = gaussians.copy()
    for _ in range(steps):
        nearest = np.argmin(((points[:, None] - moved[None]) ** 2).sum(-1), axis=1)
        source = moved[nearest]
        turn, _ = Rotation.align_vectors(points - points.mean(0), source - source.mean(0))
        moved = turn.apply(moved - source.mean(0)) + points.mean(0)
    return float(np.linalg.norm(moved.mean(0) - gaussians.mean(0)))


@pytest.fixture(scope="module")
def frame():
    return RigidScene(size=96).frame(0.0)


def block_shift(frame, settings=None) -> float:
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "image_size": 48, **(settings or {})}))
    model.fit_canonical(frame)
    block = model.gaussians.labels == TARGET_ID
    points, _, labels = frame.backproject()  # the 96 px frame's own points
    return icp_shift(model.gaussians.means[block].detach().double().numpy(), points[labels == TARGET_ID].double().numpy())


def test_registered_gaussians_sit_where_an_icp_onto_frame_0_leaves_them(frame):
    # Measured: 2.0 mm registered (the model's ICP takes 5 steps, this one 10), 5.5 mm without.
    registered, fitted = block_shift(frame, {"canonical.register": True}), block_shift(frame, {"canonical.register": False})
    assert registered < 0.5 * fitted, (registered, fitted)


def test_seen_points_come_at_the_frames_own_resolution(frame):
    native = WorldModel(world_model_config("small", {**SYNTHETIC, "image_size": 48})).seen_points(frame)
    coarse = WorldModel(world_model_config("small", {**SYNTHETIC, "image_size": 48, "native_points": False})).seen_points(frame)
    torch.testing.assert_close(native[0], frame.backproject()[0])
    assert len(native[0]) == pytest.approx(4 * len(coarse[0]), rel=0.05)


def pinhole_points(frame, label: int) -> np.ndarray:
    """[M, 3] world points of the pixels of ``label`` with a depth return, by the pinhole model
    written out here: pixel centres at integer + 0.5, OpenCV camera, world-to-camera viewmats."""
    out = []
    for depth, seg, K, view in zip(frame.depth.double().numpy(), frame.segmentation.numpy(), frame.Ks.double().numpy(),
                                   frame.viewmats.double().numpy()):
        v, u = np.nonzero((seg == label) & (depth > 0))
        z = depth[v, u]
        camera = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
        out.append((camera - view[:3, 3]) @ view[:3, :3])  # R^T (x - t), row by row
    return np.concatenate(out)


@pytest.mark.parametrize("native_init", [True, False])
def test_canonical_gaussians_are_drawn_from_the_frames_own_pixels(native_init):
    # A 2 cm block: about 4x as many pixels in the 96 px frame as at the model's 48 px, where
    # it has fewer than min_per_label (64). No canonical iterations and no split, so the
    # Gaussians are where they were drawn.
    frame = RigidScene(size=96, half_size=(0.01, 0.01, 0.01)).frame(0.0)
    settings = {**SYNTHETIC, "image_size": 48, "canonical.iters": 0, "canonical.densify_to": SYNTHETIC["canonical.num_gaussians"], "canonical.native_init": native_init}
    model = WorldModel(world_model_config("small", settings))
    model.fit_canonical(frame)
    drawn = model.gaussians.means[model.gaussians.labels == TARGET_ID].detach().double().numpy()
    native, coarse = pinhole_points(frame, TARGET_ID), pinhole_points(model.prepare(frame), TARGET_ID)
    assert len(coarse) < 64 <= len(native), (len(coarse), len(native))
    source = native if native_init else coarse
    assert len(drawn) >= min(64, len(source))
    nearest = np.sqrt(((drawn[:, None] - source[None]) ** 2).sum(-1)).min(1)
    assert nearest.max() < 1e-5, nearest.max()
