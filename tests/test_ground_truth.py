"""Forecast truth and metrics against closed forms: points on a body turning about an axis that
is not the origin (scipy's Rotation builds the poses and the expected points), where the
centroid's and the points' errors differ."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.rotations import quat_to_matrix
from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err, track_err


def pose(p, rot: Rotation) -> torch.Tensor:
    x, y, z, w = rot.as_quat()  # scipy is xyzw
    return torch.tensor([*p, w, x, y, z], dtype=torch.float64)


def test_quaternion_matrix_is_scipys():
    rots = Rotation.random(50, random_state=0)
    quats = torch.tensor(np.roll(rots.as_quat(), 1, axis=1))  # xyzw -> wxyz
    torch.testing.assert_close(quat_to_matrix(quats), torch.tensor(rots.as_matrix()), atol=1e-12, rtol=0)


def test_attached_points_follow_a_turning_body():
    """A body at c0 = (0.3, -0.2, 0.1), oriented by R0, translates by d and turns by 40 degrees
    about its own vertical axis: each point's truth is R(x0 - c0) + c0 + d, in closed form."""
    rng = np.random.default_rng(0)
    c0, d = np.array([0.3, -0.2, 0.1]), np.array([0.05, 0.02, -0.01])
    R0 = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    turn = Rotation.from_euler("z", 40, degrees=True)
    points = c0 + rng.normal(scale=0.04, size=(200, 3))
    attached = BodyAttachment(torch.tensor(points), pose(c0, R0).expand(200, 7))
    moved = attached.at(pose(c0 + d, turn * R0).expand(200, 7))
    expected = turn.apply(points - c0) + c0 + d
    np.testing.assert_allclose(moved.numpy(), expected, atol=1e-6)
    # At the canonical pose every point is where it was seen.
    np.testing.assert_allclose(attached.at(pose(c0, R0).expand(200, 7)).numpy(), points, atol=1e-6)


def test_a_held_still_prediction_of_a_ring_turning_about_its_centre():
    """Points on a ring of radius r turning by theta about its centre: their centroid does not
    move, so traj_err is 0, while every point is 2 r sin(theta / 2) from where it was."""
    r, theta = 0.05, math.radians(60)
    a = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    ring = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], -1) + [0.1, 0.2, 0.3]
    body = pose([0.1, 0.2, 0.3], Rotation.identity())
    attached = BodyAttachment(torch.tensor(ring), body.expand(36, 7))
    true = attached.at(pose([0.1, 0.2, 0.3], Rotation.from_euler("z", theta)).expand(36, 7))
    still = torch.tensor(ring, dtype=torch.float32)
    assert traj_err(still, true) == pytest.approx(0.0, abs=1e-7)
    assert track_err(still, true) == pytest.approx(2 * r * math.sin(theta / 2), rel=1e-5)
