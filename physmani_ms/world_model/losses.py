"""The world model's photometric objective (paper Eq. 4, Appendix A.1).

    loss = (1 - l) * L1(I, I^) + l * (1 - SSIM(I, I^)) + (1 - l) * L1(D, D^) + l * (1 - SSIM(D, D^))

with l = ``lambda_ssim`` (0.2). RGB is in [0, 1]; depth (metres) is divided by ``depth_scale`` so
that it lies in about [0, 1] like RGB, and its L1 term counts only pixels with a depth return in
the observation (depth 0 = none). SSIM is ``pytorch_msssim.ssim`` (11-px Gaussian window,
data range 1), averaged over the C views. Shapes: rendered and observed RGB [C, H, W, 3], depth
[C, H, W].
"""

from __future__ import annotations

import torch
from pytorch_msssim import ssim


def image_ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [C, H, W, ch] image stacks with values in [0, 1]."""
    return ssim(a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2), data_range=1.0, size_average=True)


def render_loss(rgb: torch.Tensor, depth: torch.Tensor, obs_rgb: torch.Tensor, obs_depth: torch.Tensor,
                lambda_ssim: float = 0.2, depth_scale: float = 2.0) -> torch.Tensor:
    """The scalar loss of Eq. 4 between a render and an observation (shapes in the module docstring)."""
    valid = (obs_depth > 0).to(depth.dtype)
    d, d_obs = depth / depth_scale * valid, obs_depth / depth_scale
    l1_rgb = (rgb - obs_rgb).abs().mean()
    l1_depth = ((d - d_obs).abs() * valid).sum() / valid.sum().clamp_min(1.0)
    ssim_rgb = image_ssim(rgb, obs_rgb)
    ssim_depth = image_ssim(d[..., None].clamp(0, 1), d_obs[..., None].clamp(0, 1))
    return ((1 - lambda_ssim) * (l1_rgb + l1_depth) + lambda_ssim * (2.0 - ssim_rgb - ssim_depth))
