"""A known rigid motion rendered as posed RGB-D frames: a chequered table of Gaussians and a
block of Gaussians (centres 8 cm a side by default; ``half_size`` m) translating (and optionally
turning about z) at a constant rate. Ground truth comes from the closed-form motion; frames are
rendered with the project's rasteriser, and the block's pixels carry segmentation id 1 (table 0)."""

from __future__ import annotations

import math

import torch

from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.rasterizer import rasterize
from physmani_ms.world_model_eval.streams import Stream

TARGET_ID = 1
DT = 0.05  # s between the scene's frames
# The small preset's settings over which the world-model tests and the collapse benchmark fit
# this scene: its frames' own 48 px, fewer Gaussians and a shorter canonical stage, and none of
# small's four cuts for the CPU's time (measured on the simulator's streams), which this small
# scene does not need: every view per iteration, the whole history term, the ICP on every point,
# the refit in T steps.
SYNTHETIC = {"image_size": None, "canonical.num_gaussians": 800, "canonical.densify_to": 900, "canonical.iters": 100,
             "canonical.densify_at": 80, "update.views": 4, "update.history_gaussians": 0, "recovery.icp_points": 0,
             "recovery.refit_iters": None}


def look_at(eye, target=(0.0, 0.0, 0.05)) -> torch.Tensor:
    """World-to-camera [4, 4] (OpenCV: x right, y down, z forward) of a camera at ``eye``."""
    eye, target = torch.tensor(eye), torch.tensor(target)
    z = torch.nn.functional.normalize(target - eye, dim=0)
    x = torch.nn.functional.normalize(torch.linalg.cross(z, torch.tensor([0.0, 0.0, 1.0])), dim=0)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    view = torch.eye(4)
    view[:3, :3], view[:3, 3] = R, -R @ eye
    return view


class RigidScene:
    def __init__(self, velocity=(0.3, 0.0, 0.0), yaw_rate: float = 0.0, size: int = 48, half_size=(0.04, 0.04, 0.04)):
        self.velocity, self.yaw_rate, self.size = torch.tensor(velocity), yaw_rate, size
        u = torch.linspace(-0.4, 0.4, 28)
        gx, gy = torch.meshgrid(u, u, indexing="ij")
        self.table = torch.stack([gx.flatten(), gy.flatten(), torch.zeros(gx.numel())], -1)
        chequer = ((gx.flatten() / 0.1).floor() + (gy.flatten() / 0.1).floor()) % 2
        self.table_colors = torch.stack([0.3 + 0.5 * chequer, 0.4 + 0.2 * chequer, 0.5 - 0.3 * chequer], -1)
        bx, by, bz = torch.meshgrid(*(torch.linspace(-h, h, 1 + round(h / 0.01)) for h in half_size), indexing="ij")
        bz = bz + 0.05
        self.block = torch.stack([bx.flatten(), by.flatten(), bz.flatten()], -1) + torch.tensor([-0.1, 0.0, 0.0])
        self.block_colors = torch.stack([0.9 + 0 * bx.flatten(), 0.2 + 3 * (bx.flatten() + 0.04), 0.1 + 3 * (bz.flatten() - 0.01)], -1).clamp(0, 1)
        self.viewmats = torch.stack([look_at((0.6, 0.0, 0.6)), look_at((0.0, 0.6, 0.6)), look_at((-0.4, -0.5, 0.7))])
        f = 0.9 * size
        self.Ks = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]).expand(3, 3, 3).clone()

    def block_at(self, t: float) -> torch.Tensor:
        """The block's Gaussians [M, 3] at time t: turned by yaw_rate * t about its centre's
        vertical axis, its centre translated by velocity * t."""
        c0 = self.block.mean(0)
        a = self.yaw_rate * t
        R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        return (self.block - c0) @ R.T + c0 + self.velocity * t

    def centre(self, t: float) -> torch.Tensor:
        return self.block.mean(0) + self.velocity * t

    def pose(self, t: float) -> torch.Tensor:
        """[7] the block's pose (p xyz, q wxyz): its centre, and its yaw about z."""
        a = self.yaw_rate * t
        return torch.cat([self.centre(t), torch.tensor([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])])

    def stream(self, num_frames: int, dt: float = 0.05, seed: int = 0) -> Stream:
        """Frames k * dt, with the truth: the table (id 0) at rest at the origin, the block (id 1)."""
        table = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        poses = torch.stack([torch.stack([table, self.pose(k * dt)]) for k in range(num_frames)])
        return Stream("synthetic", seed, dt, TARGET_ID, [self.frame(k * dt) for k in range(num_frames)],
                      torch.tensor([0, TARGET_ID]), poses)

    def frame(self, t: float) -> RGBDFrame:
        means = torch.cat([self.table, self.block_at(t)])
        n, nb = len(means), len(self.block)
        quats = torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4)
        scales = torch.full((n, 3), 0.018)
        opac = torch.full((n,), 0.99)
        colors = torch.cat([self.table_colors, self.block_colors])
        out, alpha = rasterize(means, quats, scales, opac, colors, self.viewmats, self.Ks, self.size, self.size)
        is_block = torch.cat([torch.zeros(len(self.table)), torch.ones(nb)])[:, None].expand(n, 3)
        mask, _ = rasterize(means, quats, scales, opac, is_block, self.viewmats, self.Ks, self.size, self.size,
                            render_mode="RGB")
        seg = (mask[..., 0] > 0.5 * alpha[..., 0]).long() * TARGET_ID
        depth = out[..., 3] * (alpha[..., 0] > 0.5)
        return RGBDFrame(out[..., :3].clamp(0, 1), depth, self.viewmats, self.Ks, seg)
