"""3D Gaussians: the world model's parameters, and their initialisation from posed RGB-D frames.

Parameters (``nn.Parameter``, N Gaussians, world frame, metres):
- ``means`` [N, 3];
- ``log_scales`` [N, 3] (scales = exp, linear standard deviations);
- ``quats`` [N, 4] rotations, **wxyz** (normalised where used);
- ``opacity_logits`` [N] (opacities = sigmoid);
- ``colors`` [N, 3] RGB in [0, 1] (degree-0 colour).

Initialisation follows the paper's Appendix A.1: N points sampled from the union of the C
cameras' back-projected depth, scale 0.04 m, identity rotation, opacity 1 (stored as 0.99, the
rasteriser's alpha cap), colour of the pixel each point came from.

:class:`RGBDFrame` holds one time step of C posed cameras: ``rgb`` [C, H, W, 3] float in [0, 1],
``depth`` [C, H, W] metres (0 = no return), ``viewmats`` [C, 4, 4] world-to-camera OpenCV, ``Ks``
[C, 3, 3]. :meth:`RGBDFrame.from_maniskill_obs` reads ManiSkill's rgbd observation, whose depth
is int16 millimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

INIT_SCALE = 0.04
INIT_OPACITY = 0.99


@dataclass
class RGBDFrame:
    rgb: torch.Tensor
    depth: torch.Tensor
    viewmats: torch.Tensor
    Ks: torch.Tensor

    @classmethod
    def from_maniskill_obs(cls, obs: dict, env_index: int = 0, cameras: tuple[str, ...] | None = None) -> "RGBDFrame":
        """One env's cameras from a ManiSkill ``rgbd`` observation dict."""
        cameras = tuple(cameras or obs["sensor_data"].keys())
        data, params = obs["sensor_data"], obs["sensor_param"]
        rgb = torch.stack([data[c]["rgb"][env_index] for c in cameras]).float() / 255.0
        depth = torch.stack([data[c]["depth"][env_index, ..., 0] for c in cameras]).float() / 1000.0
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
        viewmats = torch.stack([torch.cat([params[c]["extrinsic_cv"][env_index].float(), bottom]) for c in cameras])
        Ks = torch.stack([params[c]["intrinsic_cv"][env_index].float() for c in cameras])
        return cls(rgb.cpu(), depth.cpu(), viewmats.cpu(), Ks.cpu())

    def backproject(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World points [M, 3] and their colours [M, 3] of every pixel with a depth return
        (pixel centres at integer + 0.5)."""
        C, H, W = self.depth.shape
        v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
        pts, cols = [], []
        for c in range(C):
            valid = self.depth[c] > 0
            z = self.depth[c][valid]
            K = self.Ks[c]
            cam = torch.stack([(u[valid] - K[0, 2]) * z / K[0, 0], (v[valid] - K[1, 2]) * z / K[1, 1], z], -1)
            R, t = self.viewmats[c, :3, :3], self.viewmats[c, :3, 3]
            pts.append((cam - t) @ R)  # R^T (x_cam - t)
            cols.append(self.rgb[c][valid])
        return torch.cat(pts), torch.cat(cols)


class Gaussians(nn.Module):
    """A fixed-size set of 3D Gaussians (see the module docstring for conventions)."""

    def __init__(self, means, log_scales, quats, opacity_logits, colors):
        super().__init__()
        self.means = nn.Parameter(means)
        self.log_scales = nn.Parameter(log_scales)
        self.quats = nn.Parameter(quats)
        self.opacity_logits = nn.Parameter(opacity_logits)
        self.colors = nn.Parameter(colors)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def scales(self) -> torch.Tensor:
        return self.log_scales.exp()

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @classmethod
    def from_frame(cls, frame: RGBDFrame, num: int, generator: torch.Generator | None = None) -> "Gaussians":
        """``num`` Gaussians sampled (without replacement where possible) from the frame's
        back-projected depth points."""
        points, colors = frame.backproject()
        if len(points) == 0:
            raise ValueError("the frame has no depth returns to initialise Gaussians from (all depths are 0)")
        if num <= len(points):
            idx = torch.randperm(len(points), generator=generator)[:num]
        else:
            idx = torch.randint(len(points), (num,), generator=generator)
        n = len(idx)
        quats = torch.zeros((n, 4))
        quats[:, 0] = 1.0
        return cls(
            means=points[idx].clone(),
            log_scales=torch.full((n, 3), math.log(INIT_SCALE)),
            quats=quats,
            opacity_logits=torch.full((n,), math.log(INIT_OPACITY / (1 - INIT_OPACITY))),
            colors=colors[idx].clone(),
        )
