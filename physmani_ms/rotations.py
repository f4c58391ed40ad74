"""Rotation maths in torch, for every package: quaternions, matrices, rotation vectors and the 6D
representation.

Conventions: quaternions are ``wxyz`` (scalar first), [..., 4], and are normalised where a
function says so; matrices act on column vectors (``world = R @ local``), [..., 3, 3]; a rotation
vector is axis times angle (rad), [3]. The 6D representation (Zhou et al.; 3DFA) is the first
two columns of the matrix, ``[r00, r10, r20, r01, r11, r21]``. Batched over leading dims.
"""

from __future__ import annotations

import math

import torch

CONJUGATE = (1.0, -1.0, -1.0, -1.0)  # times a unit wxyz quaternion: its inverse


def quat_to_matrix(quats: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz quaternions (normalised here) -> [..., 3, 3] rotation matrices."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*quats.shape[:-1], 3, 3)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 4] wxyz with w >= 0 (Shepperd's method, branch-free)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = torch.stack([
        torch.stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], 1 - m00 + m11 - m22, m[..., 2, 1] + m[..., 1, 2]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2], 1 - m00 - m11 + m22], -1),
    ], dim=-2)  # [..., 4, 4]: row k is 4 q q_k, best conditioned where |q_k| is largest
    best = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1).argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of wxyz quaternions [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz -> its conjugate, the inverse of a unit quaternion."""
    return q * q.new_tensor(CONJUGATE)


def quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    """One rotation q [4] (wxyz, w >= 0) as a rotation vector [3]."""
    angle = 2 * math.acos(min(1.0, float(q[0])))
    return q[1:] / q[1:].norm() * angle if angle > 0 else torch.zeros_like(q[1:])


def rotvec_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """One rotation vector [3] as a quaternion [4] (wxyz)."""
    angle = float(rotvec.norm())
    axis = rotvec / angle if angle > 0 else rotvec
    return torch.cat([rotvec.new_tensor([math.cos(angle / 2)]), axis * math.sin(angle / 2)])


def yaw_quaternions(yaw: torch.Tensor) -> torch.Tensor:
    """[b, 4] wxyz quaternions of rotations by ``yaw`` [b] (rad) about the world z axis."""
    zeros = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zeros, zeros, torch.sin(yaw / 2)], dim=1)


def matrix_to_6d(m: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 6]: the first two columns, concatenated."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """[..., 6] (any two independent columns) -> [..., 3, 3] by Gram-Schmidt."""
    a, b = d6[..., :3], d6[..., 3:]
    x = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return torch.stack([x, y, torch.cross(x, y, dim=-1)], dim=-1)


def quat_to_6d(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz -> [..., 6]."""
    return matrix_to_6d(quat_to_matrix(q))


def sixd_to_quat(d6: torch.Tensor) -> torch.Tensor:
    """[..., 6] -> [..., 4] wxyz with w >= 0."""
    return matrix_to_quat(sixd_to_matrix(d6))
