"""The world model's photometric objective (paper Eq. 4, Appendix A.1).

    loss = (1 - l) * L1(I, I^) + l * (1 - SSIM(I, I^)) + (1 - l) * L1(D, D^) + l * (1 - SSIM(D, D^))

with l = ``lambda_ssim`` (0.2). RGB is in [0, 1]; depth (metres) is divided by ``depth_scale`` so
that it lies in about [0, 1] like RGB, and its L1 term counts only pixels with a depth return in
the observation (depth 0 = none). SSIM is ``pytorch_msssim.ssim`` (11-px Gaussian window,
data range 1), averaged over the C views; the loss takes RGB's and depth's in one call of its
per-channel core. Shapes: rendered and observed RGB [C, H, W, 3],
depth [C, H, W].
"""

from __future__ import annotations

import functools

import torch
from pytorch_msssim import ssim
from pytorch_msssim.ssim import _fspecial_gauss_1d, _ssim


def image_ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [C, H, W, ch] image stacks with values in [0, 1]."""
    return ssim(a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2), data_range=1.0, size_average=True)


@functools.cache
def _ssim_window(channels: int) -> torch.Tensor:
    """``pytorch_msssim.ssim``'s default window (11 px, sigma 1.5), one per channel."""
    return _fspecial_gauss_1d(11, 1.5).repeat([channels, 1, 1, 1])


def render_loss(rgb: torch.Tensor, depth: torch.Tensor, obs_rgb: torch.Tensor, obs_depth: torch.Tensor,
                lambda_ssim: float = 0.2, depth_scale: float = 2.0) -> torch.Tensor:
    """The scalar loss of Eq. 4 between a render and an observation (shapes in the module docstring)."""
    valid = (obs_depth > 0).to(depth.dtype)
    d, d_obs = depth / depth_scale * valid, obs_depth / depth_scale
    l1_rgb = (rgb - obs_rgb).abs().mean()
    l1_depth = ((d - d_obs).abs() * valid).sum() / valid.sum().clamp_min(1.0)
    ours = torch.cat([rgb, d[..., None].clamp(0, 1)], -1).permute(0, 3, 1, 2)
    theirs = torch.cat([obs_rgb, d_obs[..., None].clamp(0, 1)], -1).permute(0, 3, 1, 2)
    per_channel, _ = _ssim(ours, theirs, data_range=1.0, win=_ssim_window(4), size_average=False)  # [C, 4]
    ssim_rgb, ssim_depth = per_channel[:, :3].mean(), per_channel[:, 3].mean()
    return ((1 - lambda_ssim) * (l1_rgb + l1_depth) + lambda_ssim * (2.0 - ssim_rgb - ssim_depth))


# ---- geometric terms of the online updates (ours, not the paper's Eq. 4) ---------------------
# Positions are world metres. Neighbour indices are found without gradients (scipy's cKDTree,
# docs/background.md Sec. 2) and the positions are gathered in torch, so gradients reach the means.

LABEL_GAP = 1000.0  # m: segmentation ids spread this far apart in x keep every match within a label


def _lift(x: torch.Tensor, labels: torch.Tensor):
    """[N, 3] points as a float64 array with each label moved ``LABEL_GAP`` m apart in x."""
    x = x.detach().double().cpu().clone()
    x[:, 0] += LABEL_GAP * labels.cpu().double()
    return x.numpy()


def nearest_same_label(queries: torch.Tensor, query_labels: torch.Tensor, points: torch.Tensor,
                       point_labels: torch.Tensor) -> torch.Tensor:
    """[M] index into ``points`` [N, 3] of the nearest point with the same label as each of the
    ``queries`` [M, 3] (labels [M] / [N], ints; a query whose label no point has gets its
    nearest point of the nearest label, so callers drop those). The queries run on torch's
    thread count."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(_lift(points, point_labels)).query(_lift(queries, query_labels), k=1, workers=torch.get_num_threads())
    return torch.as_tensor(idx, dtype=torch.long, device=points.device)


def point_loss(means: torch.Tensor, labels: torch.Tensor, observed: torch.Tensor, observed_labels: torch.Tensor,
               cap: float = 0.05) -> torch.Tensor:
    """Mean distance (m) from each observed point [M, 3] to the nearest Gaussian ``means``
    [N, 3] of its own segmentation id, each distance capped at ``cap``; observed points whose
    id no Gaussian has are left out. Gathers by repeated indices here and in
    :func:`rigidity_loss` use ``index_select``, whose CPU backward sums in a fixed order; plain
    indexing's backward (``index_put_`` with accumulation) sums in parallel in no fixed order,
    and the updates of two runs then drift apart (tests/test_world_model_reproducible.py)."""
    keep = torch.isin(observed_labels, labels)
    observed, observed_labels = observed[keep], observed_labels[keep]
    if len(observed) == 0:
        return means.sum() * 0.0
    idx = nearest_same_label(observed, observed_labels, means, labels)
    return torch.linalg.norm(means.index_select(0, idx) - observed.to(means), dim=-1).clamp_max(cap).mean()


def rigidity_neighbours(means: torch.Tensor, labels: torch.Tensor, k: int) -> torch.Tensor:
    """[N, k] indices of each Gaussian's k nearest other Gaussians of its own label (the
    canonical neighbourhoods of :func:`rigidity_loss`). Where a label has k or fewer members,
    the missing neighbours are the Gaussian itself, which adds nothing to the loss."""
    from scipy.spatial import cKDTree

    x = _lift(means, labels)
    _, idx = cKDTree(x).query(x, k=k + 1)
    idx = torch.as_tensor(idx[:, 1:], dtype=torch.long)
    own = torch.arange(len(idx))[:, None].expand_as(idx)
    labels = labels.cpu()
    return torch.where(labels[idx] == labels[:, None], idx, own).to(means.device)


def neighbour_distances(means: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """[N, k] |x_i - x_j| (m) of each Gaussian i of ``means`` [N, 3] and its ``neighbours`` [N, k] j
    (gathered by ``index_select``, as in :func:`point_loss`)."""
    return torch.linalg.norm(means[:, None] - means.index_select(0, neighbours.reshape(-1)).view(*neighbours.shape, 3), dim=-1)


def rigidity_loss(means: torch.Tensor, neighbours: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """Mean |(|x_i - x_j|) - (|x0_i - x0_j|)| (m) over each Gaussian i and its canonical
    ``neighbours`` [N, k] j, with ``rest`` [N, k] their canonical distances
    (:func:`neighbour_distances` of the canonical means, made once): zero for any rigid motion of
    every neighbourhood."""
    return (neighbour_distances(means, neighbours) - rest).abs().mean()
