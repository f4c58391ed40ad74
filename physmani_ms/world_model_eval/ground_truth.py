"""The simulator's truth for points on moving bodies: where a point seen at the canonical frame is
at any later frame.

Each point is attached to the body it lies on (by its segmentation id) at the canonical frame:
its local coordinates are ``x_local = R_0^T (x_0 - p_0)``, with the body's world pose
``(p_0, R_0)`` then. At frame k its true world position is ``R_k x_local + p_k``. Poses are [.., 7]
``p xyz`` (m) then ``q wxyz``; points [N, 3] in the world frame (m).

This is the reference of the forecast metrics :func:`traj_err` (the distance between the
centroids of a model's predicted and true positions of the same points, paper Table 2) and
:func:`track_err` (the mean distance of each point to its own true position, the tracking error
of dynamic-Gaussian work).
"""

from __future__ import annotations

import torch

from physmani_ms.rotations import quat_to_matrix


class BodyAttachment:
    """Points [N, 3] attached, at the canonical frame, to the bodies whose poses there are
    ``poses`` [N, 7] (one row per point: the pose of the body the point lies on)."""

    def __init__(self, points: torch.Tensor, poses: torch.Tensor):
        points, poses = points.detach().double().cpu(), poses.double().cpu()
        R = quat_to_matrix(poses[:, 3:])
        self.local = torch.einsum("nji,nj->ni", R, points - poses[:, :3])  # R^T (x - p)

    def at(self, poses: torch.Tensor) -> torch.Tensor:
        """[N, 3] the points' true world positions when their bodies are at ``poses`` [N, 7]."""
        poses = poses.double().cpu()
        return (torch.einsum("nij,nj->ni", quat_to_matrix(poses[:, 3:]), self.local) + poses[:, :3]).float()


def traj_err(predicted: torch.Tensor, true: torch.Tensor) -> float:
    """Distance (m) between the centroids of the predicted [N, 3] and true [N, 3] positions."""
    return float(torch.linalg.norm(predicted.detach().cpu().double().mean(0) - true.cpu().double().mean(0)))


def track_err(predicted: torch.Tensor, true: torch.Tensor) -> float:
    """Mean over points of each predicted position's distance (m) to its own true position."""
    return float(torch.linalg.norm(predicted.detach().cpu().double() - true.cpu().double(), dim=-1).mean())
