"""Training augmentation of the scene and its label together: a random planar rigid motion (SE(2)
about the table's normal, the world z axis).

Each sample b is turned by ``yaw[b]`` (rad) about the vertical axis through the workspace's xy
centre and then shifted by ``shift[b]`` (m, world xy). Everything in the world frame moves with it:
the observation's points (``xyz``), the proprioception's TCP poses, the waypoints' poses, the
moving target's pose where given (``target_weight``'s labels), and a dynamics source's Gaussians and velocity components (v and w turn with the scene; the components'
translation part t = v - w x p becomes R t - w' x d for the motion's offset d = c + s - R c).
Images, segmentation and openness are unchanged: the cameras see the same pixels, now lifted to
other world points.
"""

from __future__ import annotations

import torch

from physmani_ms.policy.observation import PolicyObservation
from physmani_ms.rotations import quat_multiply, yaw_quaternions


def draw_motions(b: int, max_yaw: float, max_shift: float, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``b`` motions: ``yaw`` [b] uniform in +-``max_yaw`` rad, ``shift`` [b, 2] uniform in
    +-``max_shift`` m per axis (CPU tensors; rows can be sliced)."""
    return dict(yaw=(torch.rand(b, generator=generator) * 2 - 1) * max_yaw,
                shift=(torch.rand((b, 2), generator=generator) * 2 - 1) * max_shift)


def _poses(poses: torch.Tensor, rotation: torch.Tensor, offset: torch.Tensor, turn: torch.Tensor) -> torch.Tensor:
    """Poses [B, N, >= 7] (p, wxyz, then anything) moved: p -> R p + d, q -> q_yaw * q."""
    p = torch.einsum("bij,bnj->bni", rotation, poses[..., :3]) + offset[:, None]
    q = quat_multiply(turn[:, None].expand(-1, poses.shape[1], -1), poses[..., 3:7])
    return torch.cat([p, q, poses[..., 7:]], dim=-1)


def apply_motions(obs: PolicyObservation, waypoints: torch.Tensor, motions: dict[str, torch.Tensor],
                  centre: tuple[float, float], targets: torch.Tensor | None = None
                  ) -> tuple[PolicyObservation, torch.Tensor, torch.Tensor | None]:
    """``obs``, ``waypoints`` [B, J, 8] and ``targets`` [B, 7] or [B, K, 7] (poses, or None) moved by
    ``motions`` (:func:`draw_motions`, B rows) about the vertical axis through ``centre`` (world
    xy, m); see the module docstring."""
    device = obs.xyz.device
    yaw, shift = motions["yaw"].to(device).float(), motions["shift"].to(device).float()
    cos, sin, zero, one = yaw.cos(), yaw.sin(), torch.zeros_like(yaw), torch.ones_like(yaw)
    rotation = torch.stack([cos, -sin, zero, sin, cos, zero, zero, zero, one], dim=-1).reshape(-1, 3, 3)
    c = torch.tensor([*centre, 0.0], device=device)
    offset = c + torch.cat([shift, torch.zeros_like(shift[:, :1])], dim=-1) - rotation @ c
    turn = yaw_quaternions(yaw)
    b = yaw.shape[0]
    xyz = torch.einsum("bij,bnj->bni", rotation, obs.xyz.reshape(b, -1, 3)) + offset[:, None]
    moved = PolicyObservation(**{**obs.__dict__, "xyz": xyz.reshape(obs.xyz.shape),
                                 "proprio": _poses(obs.proprio, rotation, offset, turn)})
    if obs.gaussians is not None:
        moved.gaussians = torch.einsum("bij,bnj->bni", rotation, obs.gaussians) + offset[:, None]
        comps = obs.components
        w = torch.einsum("bij,bnj->bni", rotation, comps[..., [5, 4, 3]])
        t = torch.einsum("bij,bnj->bni", rotation, comps[..., :3]) - torch.cross(w, offset[:, None].expand_as(w), dim=-1)
        moved.components = torch.cat([t, w[..., [2, 1, 0]]], dim=-1)
    moved_targets = None if targets is None else _poses(targets.reshape(b, -1, 7), rotation, offset, turn).reshape(targets.shape)
    return moved, _poses(waypoints, rotation, offset, turn), moved_targets
