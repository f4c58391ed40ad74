"""3D Gaussians: the world model's parameters, and their initialisation from posed RGB-D frames.

Parameters (``nn.Parameter``, N Gaussians, world frame, metres):
- ``means`` [N, 3];
- ``log_scales`` [N, 3] (scales = exp, linear standard deviations);
- ``quats`` [N, 4] rotations, **wxyz** (normalised where used);
- ``opacity_logits`` [N] (opacities = sigmoid);
- ``colors`` [N, 3] RGB in [0, 1] (degree-0 colour).

Initialisation follows the paper's Appendix A.1: N points sampled from the union of the C
cameras' back-projected depth, scale 0.04 m (``init_scale``), identity rotation, opacity 1 (stored as 0.99, the
rasteriser's alpha cap), colour of the pixel each point came from.

:class:`RGBDFrame` holds one time step of C posed cameras: ``rgb`` [C, H, W, 3] float in [0, 1],
``depth`` [C, H, W] metres (0 = no return), ``viewmats`` [C, 4, 4] world-to-camera OpenCV, ``Ks``
[C, 3, 3], and optionally ``segmentation`` [C, H, W] (int, ManiSkill per-scene ids).
:meth:`RGBDFrame.from_maniskill_obs` reads ManiSkill's rgbd observation, whose depth is int16
millimetres; :meth:`RGBDFrame.from_maniskill_pointcloud` its ``pointcloud`` observation, whose
depth is each point's exact camera z. A Gaussians set made from a segmented frame keeps, in the buffer ``labels`` [N], the
segmentation id of the pixel each Gaussian came from (-1 where unknown).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

INIT_SCALE = 0.04
INIT_OPACITY = 0.99


def unproject(depth: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor) -> torch.Tensor:
    """World points [C, H, W, 3] of every pixel centre (u + 0.5, v + 0.5) at its depth [C, H, W]
    (m, OpenCV z), with intrinsics ``Ks`` [C, 3, 3] and world -> OpenCV camera ``viewmats``
    [C, 3 or 4, 4]. Pixels without a return (depth 0) come out at the camera centre."""
    C, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype) + 0.5, torch.arange(W, dtype=depth.dtype) + 0.5,
                          indexing="ij")
    K = Ks.to(depth.dtype)[:, None, None]
    cam = torch.stack([(u - K[..., 0, 2]) * depth / K[..., 0, 0], (v - K[..., 1, 2]) * depth / K[..., 1, 1], depth], -1)
    R, t = viewmats[:, :3, :3].to(depth.dtype), viewmats[:, :3, 3].to(depth.dtype)
    return (cam - t[:, None, None]) @ R[:, None]  # R^T (x_cam - t), row vectors


def pointcloud_images(obs: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ManiSkill's ``obs_mode="pointcloud"`` points as camera images: ``rgb`` [B, C, S, S, 3]
    uint8, ``xyzw`` [B, C, S, S, 4] (world m; w = 0 where nothing was hit) and ``segmentation``
    [B, C, S, S]. Its points come camera by camera, in ``sensor_param``'s order, S x S each (square
    cameras), in pixel order; a one-line error if the count does not split so."""
    if "pointcloud" not in obs or "sensor_param" not in obs:
        raise ValueError(f"expected obs_mode='pointcloud' observations; got keys {sorted(obs)}")
    cloud = obs["pointcloud"]
    cameras = len(obs["sensor_param"])
    b, n = cloud["xyzw"].shape[:2]
    side = math.isqrt(n // cameras)
    if cameras * side * side != n:
        raise ValueError(f"{n} points are not {cameras} square camera images")
    shape = (b, cameras, side, side)
    return cloud["rgb"].reshape(*shape, 3), cloud["xyzw"].reshape(*shape, 4), cloud["segmentation"].reshape(shape)


@dataclass
class RGBDFrame:
    rgb: torch.Tensor
    depth: torch.Tensor
    viewmats: torch.Tensor
    Ks: torch.Tensor
    segmentation: torch.Tensor | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.rgb.shape[2], self.rgb.shape[1]

    def to(self, device) -> "RGBDFrame":
        seg = None if self.segmentation is None else self.segmentation.to(device)
        return RGBDFrame(self.rgb.to(device), self.depth.to(device), self.viewmats.to(device), self.Ks.to(device), seg)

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
        seg = None
        if "segmentation" in data[cameras[0]]:
            seg = torch.stack([data[c]["segmentation"][env_index, ..., 0] for c in cameras]).long().cpu()
        return cls(rgb.cpu(), depth.cpu(), viewmats.cpu(), Ks.cpu(), seg)

    @classmethod
    def from_maniskill_pointcloud(cls, obs: dict, env_index: int = 0) -> "RGBDFrame":
        """One env's cameras (``sensor_param``'s order) from a ManiSkill ``pointcloud``
        observation dict (:func:`pointcloud_images`): depth is each hit point's z in its camera's
        OpenCV frame (m), 0 where nothing was hit."""
        rgb, xyzw, seg = (t[env_index].cpu() for t in pointcloud_images(obs))
        params = obs["sensor_param"]
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
        viewmats = torch.stack([torch.cat([params[c]["extrinsic_cv"][env_index].float().cpu(), bottom]) for c in params])
        Ks = torch.stack([params[c]["intrinsic_cv"][env_index].float().cpu() for c in params])
        xyz = xyzw[..., :3].double()
        R, t = viewmats[:, :3, :3].double(), viewmats[:, :3, 3].double()
        z = (xyz @ R[:, None, 2:3].transpose(-1, -2))[..., 0] + t[:, None, None, 2]  # (R x + t)_z
        depth = torch.where(xyzw[..., 3] > 0, z, torch.zeros_like(z)).float()
        return cls(rgb.float() / 255.0, depth, viewmats, Ks, seg.long())

    def downsample(self, factor: int) -> "RGBDFrame":
        """The frame at 1/``factor`` resolution: RGB averaged over each block; segmentation taken
        at the block's top-left pixel, and depth averaged over the block's pixels with a return
        and that same id (without segmentation, over all with a return), so that a block across
        an edge takes one body's depth, not a point between two bodies; intrinsics scaled so
        that pixel centres stay at integer + 0.5."""
        if factor == 1:
            return self
        C, H, W = self.depth.shape
        if H % factor or W % factor:
            raise ValueError(f"downsample factor {factor} does not divide the frame size {W}x{H}")
        pool = torch.nn.functional.avg_pool2d
        rgb = pool(self.rgb.permute(0, 3, 1, 2), factor).permute(0, 2, 3, 1)
        seg = None if self.segmentation is None else self.segmentation[:, ::factor, ::factor].contiguous()
        returns = self.depth > 0
        if seg is not None:
            block_id = seg.repeat_interleave(factor, 1).repeat_interleave(factor, 2)
            returns &= self.segmentation == block_id
        valid = pool(returns.float()[:, None], factor)[:, 0]
        depth = pool((self.depth * returns)[:, None], factor)[:, 0] / valid.clamp_min(1e-6)
        Ks = self.Ks.clone()
        Ks[:, :2] /= factor
        return RGBDFrame(rgb, depth, self.viewmats, Ks, seg)

    def backproject(self, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World points [M, 3], their colours [M, 3] and segmentation ids [M] (-1 without
        segmentation) of every pixel with a depth return, within ``mask`` [C, H, W] if given
        (pixel centres at integer + 0.5)."""
        valid = self.depth > 0
        if mask is not None:
            valid &= mask
        labels = (self.segmentation[valid] if self.segmentation is not None
                  else torch.full((int(valid.sum()),), -1, dtype=torch.long))
        return unproject(self.depth, self.Ks, self.viewmats)[valid], self.rgb[valid], labels


def as_frame(frame: RGBDFrame | dict) -> RGBDFrame:
    """``frame`` as an :class:`RGBDFrame`: as it is, or built from ManiSkill's
    ``obs_mode="pointcloud"`` observation dict of one env (env 0 of the batch)."""
    return RGBDFrame.from_maniskill_pointcloud(frame) if isinstance(frame, dict) else frame


def resample(frame: RGBDFrame, image_size: int | None) -> RGBDFrame:
    """``frame`` at ``image_size`` x ``image_size`` px (None: as it is)."""
    if image_size is None:
        return frame
    width, height = frame.size
    if width != height or width % image_size:
        raise ValueError(f"image_size={image_size} must divide the square frame side; the frame is {width}x{height}")
    return frame.downsample(width // image_size)


class Gaussians(nn.Module):
    """A fixed-size set of 3D Gaussians (see the module docstring for conventions)."""

    def __init__(self, means, log_scales, quats, opacity_logits, colors, labels=None):
        super().__init__()
        self.means = nn.Parameter(means)
        self.log_scales = nn.Parameter(log_scales)
        self.quats = nn.Parameter(quats)
        self.opacity_logits = nn.Parameter(opacity_logits)
        self.colors = nn.Parameter(colors)
        self.register_buffer("labels", torch.full((len(means),), -1, dtype=torch.long) if labels is None else labels)

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def scales(self) -> torch.Tensor:
        return self.log_scales.exp()

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @classmethod
    def from_frame(cls, frame: RGBDFrame, num: int, generator: torch.Generator | None = None,
                   init_scale: float = INIT_SCALE, min_per_label: int = 0) -> "Gaussians":
        """``num`` Gaussians sampled (without replacement where possible) from the frame's
        back-projected depth points. With ``min_per_label`` > 0 and a segmented frame, every
        segmentation id first gets up to that many of its own points (so that a small moving
        target is not left with a handful of Gaussians); the rest are sampled uniformly."""
        points, colors, labels = frame.backproject()
        if len(points) == 0:
            raise ValueError("the frame has no depth returns to initialise Gaussians from (all depths are 0)")
        order = torch.randperm(len(points), generator=generator)
        if min_per_label > 0 and frame.segmentation is not None:
            # Rank of each point within its label, in the random order; the first
            # min_per_label of every label go to the front.
            shuffled = labels[order]
            by_label = torch.argsort(shuffled, stable=True)
            counts = torch.bincount(shuffled - shuffled.min())
            starts = torch.cumsum(counts, 0) - counts
            rank = torch.empty_like(by_label)
            rank[by_label] = torch.arange(len(by_label)) - starts[shuffled[by_label] - shuffled.min()]
            order = order[torch.argsort((rank >= min_per_label).long(), stable=True)]
        if num <= len(points):
            idx = order[:num]
        else:
            idx = torch.cat([order, torch.randint(len(points), (num - len(points),), generator=generator)])
        n = len(idx)
        quats = torch.zeros((n, 4))
        quats[:, 0] = 1.0
        return cls(
            means=points[idx].clone(),
            log_scales=torch.full((n, 3), math.log(init_scale)),
            quats=quats,
            opacity_logits=torch.full((n,), math.log(INIT_OPACITY / (1 - INIT_OPACITY))),
            colors=colors[idx].clone(),
            labels=labels[idx].clone(),
        )
