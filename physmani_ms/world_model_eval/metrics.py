"""Forecast metrics of paper Table 2, for one predicted frame against the observed one.

Images are [C, H, W, 3] RGB in [0, 1] and [C, H, W] depth in metres (0 = no return); a metric
over "all four cameras" pools the pixels of every view. ``mask`` [C, H, W] (bool) selects the
moving target's pixels from the observation's segmentation.

- ``psnr``: 10 log10(1 / MSE) over all RGB values (dB).
- ``ssim``: mean SSIM of the views (``pytorch_msssim``, 11-px window, data range 1).
- ``log_rmse``: sqrt(mean((log d^ - log d)^2)) over pixels where both depths are > 0.
- ``target_psnr``: PSNR over the target's pixels only; NaN where the target is not visible.
- ``target_centre``: the target's centre as the mean of its points (``ground_truth.traj_err``
  compares a model's points with their truth).

LPIPS needs weights that cannot be obtained offline; :mod:`lpips` computes it from a local file.
"""

from __future__ import annotations

import math

import torch

from physmani_ms.world_model.losses import image_ssim


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR (dB) of RGB [C, H, W, 3] images, over the ``mask`` [C, H, W] pixels if given."""
    err = (pred.clamp(0, 1) - target) ** 2
    if mask is not None:
        if not bool(mask.any()):
            return math.nan
        err = err[mask]
    mse = float(err.mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> float:
    return float(image_ssim(pred.clamp(0, 1), target))


def log_rmse(pred_depth: torch.Tensor, depth: torch.Tensor) -> float:
    valid = (pred_depth > 0) & (depth > 0)
    if not bool(valid.any()):
        return math.nan
    return float(torch.sqrt(((pred_depth[valid].log() - depth[valid].log()) ** 2).mean()))


def target_centre(points: torch.Tensor) -> torch.Tensor:
    """Centre [3] of the target's points [M, 3] (their mean); NaN if there are none."""
    if len(points) == 0:
        return torch.full((3,), math.nan)
    return points.mean(0)

