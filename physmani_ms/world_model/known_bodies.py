"""Bodies whose motion the world model is told rather than learns: a robot's links, whose poses
come from forward kinematics of ``qpos`` (``env.unwrapped.agent.robot.links``).

Their Gaussians (found by segmentation id) are carried rigidly by each body's pose change instead of
through ``f_vel``, and forecasts hold them where they are; a forecast given the robot's plan
(``WorldModel.predict(h, robot=...)``) carries its links by the same rigid pose change. Poses are
[7]: ``p xyz`` (m, world frame) then ``q wxyz``.
"""

from __future__ import annotations

import torch

from physmani_ms.rotations import quat_conjugate, quat_multiply, quat_to_matrix

PoseMap = dict[int, torch.Tensor]  # segmentation id -> world pose [7]


def pin(means: torch.Tensor, quats: torch.Tensor, rows: torch.Tensor, at_means: torch.Tensor,
        at_quats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``means``/``quats`` [N, 3 / 4] with the ``rows`` [n] replaced by ``at_means``/``at_quats``
    [n, 3 / 4], out of place, so that gradients reach the other rows only."""
    return means.index_put((rows,), at_means.to(means)), quats.index_put((rows,), at_quats.to(quats))


def check_known_poses(required: bool, known_poses: PoseMap | None) -> None:
    """``known_poses`` must be given exactly when the config's ``known_poses`` is on."""
    if required and not known_poses:
        raise ValueError("known_poses=True in the config: fit_canonical/update need known_poses "
                         "{segmentation id: pose [7]}, e.g. of env.unwrapped.agent.robot.links")
    if not required and known_poses:
        raise ValueError("known_poses were given but the config has known_poses=False; allowed: set it True")


class KnownBodies:
    """The Gaussians (``labels`` [N]) of the ids in ``known_poses`` and their bodies' last poses."""

    def __init__(self, labels: torch.Tensor, known_poses: PoseMap | None, device: torch.device):
        self.device = device
        self.ids = (torch.tensor(sorted(known_poses), dtype=labels.dtype, device=device) if known_poses
                    else torch.zeros(0, dtype=labels.dtype, device=device))
        self.mask = torch.isin(labels, self.ids)  # [N] Gaussians that follow known poses
        self.rows = self.mask.nonzero()[:, 0]
        self.body = torch.searchsorted(self.ids, labels[self.mask])  # each one's row of ids
        self.poses = self.pose_table(known_poses)

    def pose_table(self, known_poses: PoseMap | None) -> torch.Tensor:
        """[len(ids), 7] the pose of each body of :attr:`ids`, in its order."""
        if not known_poses:
            return torch.zeros(0, 7, device=self.device)
        missing = sorted(set(self.ids.tolist()) - set(known_poses))
        if missing:
            raise ValueError(f"known_poses lack segmentation ids {missing}; given: {sorted(known_poses)}")
        return torch.stack([torch.as_tensor(known_poses[i], dtype=torch.float32) for i in self.ids.tolist()]).to(self.device)

    @torch.no_grad()
    def carry(self, means: torch.Tensor, quats: torch.Tensor, next_poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The known Gaussians of ``means`` [N, 3] / ``quats`` [N, 4] carried rigidly by their
        bodies' pose change from :attr:`poses` to ``next_poses``: x' = R' R^T (x - p) + p',
        q' = (q_b' q_b^-1) q. Returns their means [n, 3] and quats [n, 4]; None if there are none."""
        if not bool(self.mask.any()):
            return None
        then, now = self.poses[self.body], next_poses[self.body]
        R = quat_to_matrix(now[:, 3:]) @ quat_to_matrix(then[:, 3:]).transpose(-1, -2)
        carried = torch.einsum("nij,nj->ni", R, means[self.mask] - then[:, :3]) + now[:, :3]
        return carried, quat_multiply(quat_multiply(now[:, 3:], quat_conjugate(then[:, 3:])), quats[self.mask])

    def place(self, means: torch.Tensor, quats: torch.Tensor, carried) -> tuple[torch.Tensor, torch.Tensor]:
        """``means``/``quats`` [N, 3 / 4] with the known rows replaced by ``carried`` (:meth:`carry`)."""
        if carried is None:
            return means, quats
        return pin(means, quats, self.rows, *carried)
