"""Differentiable 3D Gaussian rasterisation: gsplat on CUDA tensors, pure torch on CPU tensors.

One functional entry point, :func:`rasterize`, in the style of ``gsplat.rasterization``, and
:func:`render`, the same for a :class:`~physmani_ms.world_model.gaussians.Gaussians` set:

- ``means`` [N, 3] world positions (m); ``quats`` [N, 4] rotations, **wxyz**, need not be
  normalised; ``scales`` [N, 3] linear standard deviations (m); ``opacities`` [N] in (0, 1);
  ``colors`` [N, 3] RGB in [0, 1].
- ``viewmats`` [C, 4, 4] world-to-camera transforms in the **OpenCV** convention (x right,
  y down, z forward), i.e. ManiSkill's ``extrinsic_cv`` padded with [0, 0, 0, 1];
  ``Ks`` [C, 3, 3] pinhole intrinsics (``intrinsic_cv``). Pixel centres are at integer + 0.5.
- Returns ``(render_colors, render_alphas)``: [C, H, W, 3] RGB and [C, H, W, 1] accumulated
  alpha; with ``render_mode="RGB+ED"`` the colours get a 4th channel, the expected depth
  (alpha-weighted camera z divided by alpha, as gsplat's "ED").

The device decides the implementation, up front and never by catching a failure: CUDA tensors go
to ``gsplat.rasterization`` (imported only then); CPU tensors to :func:`rasterize_torch`, which
follows gsplat's rules (EWA projection with a 0.3 px low-pass and gsplat's 1.3x-frustum clamp of
the Jacobian, 3-sigma radii, alpha clamped to
0.99 and dropped below 1/255, front-to-back compositing stopping before transmittance falls to
1e-4). One difference remains: gsplat evaluates every pixel of the 16x16 tiles a Gaussian's
3-sigma box touches, this path only the pixels inside the box, so gsplat may add contributions
beyond 3 sigma (alpha < 0.011 * opacity each).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
RENDER_MODES = ("RGB", "RGB+ED")


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int,
              render_mode: str = "RGB+ED", near_plane: float = 0.01, far_plane: float = 1e10,
              eps2d: float = 0.3) -> tuple[torch.Tensor, torch.Tensor]:
    """Render C views of N Gaussians; see the module docstring for conventions and shapes."""
    if render_mode not in RENDER_MODES:
        raise ValueError(f"invalid render_mode {render_mode!r}; allowed: {', '.join(RENDER_MODES)}")
    if means.is_cuda:
        from gsplat import rasterization

        render_colors, render_alphas, _ = rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, render_mode=render_mode,
        )
        return render_colors, render_alphas
    return rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                           render_mode=render_mode, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d)


class Render(NamedTuple):
    """C rendered views: ``rgb`` [C, H, W, 3], ``depth`` [C, H, W] expected camera z in metres
    (0 where nothing was hit; only with mode "RGB+ED"), ``alpha`` [C, H, W] accumulated opacity."""

    rgb: torch.Tensor
    depth: torch.Tensor | None
    alpha: torch.Tensor


def render(gaussians, viewmats, Ks, width: int, height: int, mode: str = "RGB+ED",
           means: torch.Tensor | None = None, quats: torch.Tensor | None = None,
           colors: torch.Tensor | None = None) -> Render:
    """Render a ``Gaussians`` set into C cameras, differentiable in every parameter. ``means``
    [N, 3], ``quats`` [N, 4] (wxyz) and ``colors`` [N, 3] replace the set's own where given,
    e.g. to render a forecast state or to paint a per-Gaussian quantity."""
    colors, alphas = rasterize(
        gaussians.means if means is None else means, gaussians.quats if quats is None else quats,
        gaussians.scales, gaussians.opacities, (gaussians.colors if colors is None else colors).clamp(0, 1),
        viewmats, Ks, width, height,
        render_mode=mode,
    )
    alpha = alphas[..., 0]
    depth = colors[..., 3] * (alpha > ALPHA_MIN) if mode == "RGB+ED" else None
    return Render(colors[..., :3], depth, alpha)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[N, 4] wxyz quaternions (normalised here) -> [N, 3, 3] rotation matrices."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*quats.shape[:-1], 3, 3)


def clamp_to_frustum(x, y, z, Ks, width: int, height: int):
    """gsplat's guard for the EWA Jacobian: camera-space x, y [C, N] clamped to 1.3x the field
    of view at depth z, so Gaussians far outside the image do not blow up to cover it."""
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tx = z * torch.minimum(torch.maximum(x / z, -lim_x_neg), lim_x_pos)
    ty = z * torch.minimum(torch.maximum(y / z, -lim_y_neg), lim_y_pos)
    return tx, ty


def project(means, quats, scales, viewmats, Ks, width: int, height: int, eps2d: float = 0.3):
    """EWA projection of N Gaussians into C cameras of ``width`` x ``height`` pixels.

    Returns camera-space depths [C, N], 2D means [C, N, 2] (px), 2D covariances [C, N, 2, 2]
    (px^2, with the ``eps2d`` low-pass added).
    """
    rot = quat_to_rotmat(quats)
    cov3d = rot @ torch.diag_embed(scales**2) @ rot.transpose(-1, -2)  # [N, 3, 3]
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]  # [C, 3, 3], [C, 3]
    cam = torch.einsum("cij,nj->cni", R, means) + t[:, None]  # [C, N, 3]
    x, y, z = cam.unbind(-1)
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    zs = z.clamp_min(1e-6)
    mean2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    tx, ty = clamp_to_frustum(x, y, zs, Ks, width, height)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs**2, zero, fy / zs, -fy * ty / zs**2], dim=-1).reshape(*zs.shape, 2, 3)
    cov_cam = R[:, None] @ cov3d[None] @ R[:, None].transpose(-1, -2)  # [C, N, 3, 3]
    cov2d = J @ cov_cam @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype)
    return z, mean2d, cov2d


def rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int,
                    render_mode: str = "RGB+ED", near_plane: float = 0.01, far_plane: float = 1e10,
                    eps2d: float = 0.3) -> tuple[torch.Tensor, torch.Tensor]:
    """The CPU implementation of :func:`rasterize` (pure torch, autograd-differentiable).

    It lists (pixel, Gaussian) pairs inside each Gaussian's 3-sigma box, keeps those with alpha
    >= 1/255, sorts them by pixel and then depth, and composites them front to back with the
    transmittance computed as exp(segmented cumsum(log1p(-alpha))) in float64.
    """
    C, N = viewmats.shape[0], means.shape[0]
    depth, mean2d, cov2d = project(means, quats, scales, viewmats, Ks, width, height, eps2d)
    a, b, c = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)  # inverse covariance (A, B, C)
    # Box radius from the largest eigenvalue; selections carry no gradient.
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
        radius = torch.ceil(3.0 * torch.sqrt(lam))
        visible = (depth > near_plane) & (depth < far_plane) & (det > 0)
        x0 = (mean2d[..., 0] - radius).floor().clamp(0, width).long()
        x1 = (mean2d[..., 0] + radius).ceil().clamp(0, width).long()
        y0 = (mean2d[..., 1] - radius).floor().clamp(0, height).long()
        y1 = (mean2d[..., 1] + radius).ceil().clamp(0, height).long()
        bw, bh = (x1 - x0) * visible, (y1 - y0) * visible
        counts = (bw * bh).reshape(-1)  # [C * N] pixels per (camera, Gaussian)
        owner = torch.repeat_interleave(torch.arange(C * N), counts)
        start = torch.cumsum(counts, 0) - counts
        local = torch.arange(int(counts.sum())) - start[owner]
        bw_o = bw.reshape(-1)[owner]
        px = x0.reshape(-1)[owner] + local % bw_o
        py = y0.reshape(-1)[owner] + local // bw_o
    cam_idx, g_idx = owner // N, owner % N
    d = torch.stack([px + 0.5, py + 0.5], dim=-1).to(means.dtype) - mean2d.reshape(-1, 2)[owner]
    A, B, Cc = conic.reshape(-1, 3)[owner].unbind(-1)
    sigma = 0.5 * (A * d[:, 0] ** 2 + Cc * d[:, 1] ** 2) + B * d[:, 0] * d[:, 1]
    alpha = (opacities[g_idx] * torch.exp(-sigma)).clamp_max(ALPHA_MAX)
    keep = ((alpha >= ALPHA_MIN) & (sigma >= 0)).detach()
    cam_idx, g_idx, px, py, alpha = cam_idx[keep], g_idx[keep], px[keep], py[keep], alpha[keep]
    pixel = (cam_idx * height + py) * width + px  # global pixel index
    with torch.no_grad():
        rank = torch.empty_like(depth, dtype=torch.long)  # depth order of each Gaussian per camera
        rank.scatter_(1, torch.argsort(depth, dim=1, stable=True), torch.arange(N).expand(C, N).contiguous())
        order = torch.argsort(pixel * N + rank[cam_idx, g_idx], stable=True)
    pixel, cam_idx, g_idx, alpha = pixel[order], cam_idx[order], g_idx[order], alpha[order]
    # Exclusive per-pixel cumulative log-transmittance.
    log1m = torch.log1p(-alpha.double())
    csum = torch.cumsum(log1m, 0)
    with torch.no_grad():
        first = torch.ones_like(pixel, dtype=torch.bool)
        first[1:] = pixel[1:] != pixel[:-1]
        seg_start = torch.cummax(torch.where(first, torch.arange(len(pixel)), 0), 0).values
    before = csum - log1m - (csum[seg_start] - log1m[seg_start])  # sum over earlier pairs in pixel
    T = torch.exp(before)
    include = (T * (1 - alpha.double()) > T_MIN).detach()
    w = (alpha.double() * T * include).to(means.dtype)
    P = C * height * width
    rgb = torch.zeros((P, 3), dtype=means.dtype).index_add(0, pixel, w[:, None] * colors[g_idx])
    acc = torch.zeros((P,), dtype=means.dtype).index_add(0, pixel, w)
    out = [rgb]
    if render_mode == "RGB+ED":
        z = torch.zeros((P,), dtype=means.dtype).index_add(0, pixel, w * depth[cam_idx, g_idx])
        out.append((z / acc.clamp_min(1e-10))[:, None])
    colors_out = torch.cat(out, dim=-1).reshape(C, height, width, -1)
    return colors_out, acc.reshape(C, height, width, 1)

