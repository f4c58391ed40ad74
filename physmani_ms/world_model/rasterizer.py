"""Differentiable 3D Gaussian rasterisation: gsplat on CUDA tensors, a native C++ kernel (or pure
torch) on CPU tensors.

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

``backend`` picks the implementation, by default from the device, up front and never by catching
a failure: ``"gsplat"`` (the default for CUDA tensors; ``gsplat.rasterization``, imported only
then), ``"native"`` (the default for CPU tensors; :mod:`.native_rasterizer`, a C++ kernel built
once) and ``"torch"`` (any device; pure torch, autograd-differentiable, the reference the native
kernel is checked against and the path for machines without a C++ compiler).

The CPU paths follow gsplat's rules: EWA projection with an ``eps2d`` = 0.3 px low-pass and
gsplat's 1.3x-frustum clamp of the Jacobian; alpha = opacity * exp(-sigma) clamped to 0.999
(no gradient where clamped) and dropped below 1/255 or where sigma < 0; front-to-back
compositing that stops, exclusively, at the pair that would bring the transmittance to 1e-4 or
below. Both project as :func:`splat` does (the native kernel in C++, checked against it) and
evaluate exactly the same (pixel, Gaussian) pairs: those whose pixel lies inside the
Gaussian's 3-sigma box, of half-width ceil(3 sqrt(lambda)), with
lambda the larger eigenvalue of the 2D covariance, its discriminant floored at 0.1 (3DGS's
rule). This box, not gsplat's whole-tile evaluation, is a deliberate choice: it keeps the native
kernel pair-for-pair equal to the torch reference and to the brute-force renderer of the tests,
and skips the pixels of a tile that lie outside the box. The one difference from gsplat is that
gsplat also evaluates the rest of every 16x16 tile the box touches, so it may add contributions
beyond 3 sigma (alpha < 0.011 * opacity each).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from physmani_ms.rotations import quat_to_matrix
from physmani_ms.world_model import native_rasterizer

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4
RENDER_MODES = ("RGB", "RGB+ED")
BACKENDS = ("gsplat", "native", "torch")


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int,
              render_mode: str = "RGB+ED", near_plane: float = 0.01, far_plane: float = 1e10,
              eps2d: float = 0.3, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Render C views of N Gaussians; see the module docstring for conventions, shapes and
    ``backend`` (None: gsplat for CUDA tensors, native for CPU tensors)."""
    if render_mode not in RENDER_MODES:
        raise ValueError(f"invalid render_mode {render_mode!r}; allowed: {', '.join(RENDER_MODES)}")
    backend = choose_backend(means.device, backend)
    if backend == "gsplat":
        from gsplat import rasterization

        render_colors, render_alphas, _ = rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, render_mode=render_mode,
        )
        return render_colors, render_alphas
    if backend == "native":
        return native_rasterizer.rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                           render_mode == "RGB+ED", near_plane, far_plane, eps2d,
                                           ALPHA_MIN, ALPHA_MAX, T_MIN)
    splats = splat(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d)
    return composite_torch(splats, opacities, colors, width, height, render_mode)


def choose_backend(device: torch.device, backend: str | None) -> str:
    """The backend for tensors on ``device``: the given one, checked, or the device's default."""
    if backend is None:
        return "gsplat" if device.type == "cuda" else "native"
    if backend not in BACKENDS:
        raise ValueError(f"invalid backend {backend!r}; allowed: {', '.join(BACKENDS)}")
    allowed = ("gsplat", "torch") if device.type == "cuda" else ("native", "torch")
    if backend not in allowed:
        raise ValueError(f"backend {backend!r} cannot render {device.type} tensors; allowed: {', '.join(allowed)}")
    return backend


class Render(NamedTuple):
    """C rendered views: ``rgb`` [C, H, W, 3], ``depth`` [C, H, W] expected camera z in metres
    (0 where nothing was hit; only with mode "RGB+ED"), ``alpha`` [C, H, W] accumulated opacity."""

    rgb: torch.Tensor
    depth: torch.Tensor | None
    alpha: torch.Tensor


def render(gaussians, viewmats, Ks, width: int, height: int, mode: str = "RGB+ED",
           means: torch.Tensor | None = None, quats: torch.Tensor | None = None,
           colors: torch.Tensor | None = None, backend: str | None = None) -> Render:
    """Render a ``Gaussians`` set into C cameras, differentiable in every parameter. ``means``
    [N, 3], ``quats`` [N, 4] (wxyz) and ``colors`` [N, 3] replace the set's own where given,
    e.g. to render a forecast state or to paint a per-Gaussian quantity; ``backend`` is
    :func:`rasterize`'s."""
    colors, alphas = rasterize(
        gaussians.means if means is None else means, gaussians.quats if quats is None else quats,
        gaussians.scales, gaussians.opacities, (gaussians.colors if colors is None else colors).clamp(0, 1),
        viewmats, Ks, width, height,
        render_mode=mode, backend=backend,
    )
    alpha = alphas[..., 0]
    depth = colors[..., 3] * (alpha > ALPHA_MIN) if mode == "RGB+ED" else None
    return Render(colors[..., :3], depth, alpha)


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

    Returns camera-space depths [C, N], 2D means [C, N, 2] (px) and 2D covariances [C, N, 3]
    as (xx, xy, yy) in px^2, with the ``eps2d`` low-pass added. The covariance is M M^T with
    M = J R_cam R diag(s), without [C, N, 3, 3] batches of tiny matmuls (slow on CPU).
    """
    N = means.shape[0]
    RS = quat_to_matrix(quats) * scales[:, None, :]  # [N, 3, 3]: rotation with scaled columns
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]  # [C, 3, 3], [C, 3]
    x, y, z = (R @ means.T + t[:, :, None]).unbind(1)  # camera coordinates, [C, N] each
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    zs = z.clamp_min(1e-6)
    mean2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    tx, ty = clamp_to_frustum(x, y, zs, Ks, width, height)
    # R_cam R diag(s) for every camera and Gaussian as one matmul: rows i, [C, N, 3] each.
    w0, w1, w2 = (R @ RS.permute(1, 0, 2).reshape(3, 3 * N)).reshape(-1, 3, N, 3).unbind(1)
    m0 = (fx / zs)[..., None] * w0 - (fx * tx / zs**2)[..., None] * w2  # rows of M = J R_cam R diag(s)
    m1 = (fy / zs)[..., None] * w1 - (fy * ty / zs**2)[..., None] * w2
    cov2d = torch.stack([(m0 * m0).sum(-1) + eps2d, (m0 * m1).sum(-1), (m1 * m1).sum(-1) + eps2d], dim=-1)
    return z, mean2d, cov2d


class Splats(NamedTuple):
    """N Gaussians projected into C cameras. Differentiable: ``depths`` [C, N] camera z (m),
    ``means2d`` [C, N, 2] (px), ``conics`` [C, N, 3] the inverse 2D covariance (A, B, C) with
    sigma = 0.5 (A dx^2 + C dy^2) + B dx dy. Not differentiable: ``boxes`` [C, N, 4] int32 pixel
    box (x0, x1, y0, y1), half-open and clamped to the image, empty where the Gaussian is not
    visible (outside the near/far planes or degenerate); ``order`` [C, N] each camera's
    Gaussians sorted by depth, ties by index."""

    depths: torch.Tensor
    means2d: torch.Tensor
    conics: torch.Tensor
    boxes: torch.Tensor
    order: torch.Tensor


def splat(means, quats, scales, viewmats, Ks, width: int, height: int, near_plane: float = 0.01,
          far_plane: float = 1e10, eps2d: float = 0.3) -> Splats:
    """Project, invert the 2D covariances and bound each splat by its 3-sigma box (module
    docstring): the torch compositor's input, and what the native kernel's projection matches."""
    depth, mean2d, cov2d = project(means, quats, scales, viewmats, Ks, width, height, eps2d)
    a, b, c = cov2d.unbind(-1)
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)
    with torch.no_grad():  # selections carry no gradient
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
        radius = torch.ceil(3.0 * torch.sqrt(lam))
        visible = (depth > near_plane) & (depth < far_plane) & (det > 0)
        x0 = (mean2d[..., 0] - radius).floor().clamp(0, width)
        x1 = (mean2d[..., 0] + radius).ceil().clamp(0, width)
        y0 = (mean2d[..., 1] - radius).floor().clamp(0, height)
        y1 = (mean2d[..., 1] + radius).ceil().clamp(0, height)
        boxes = torch.stack([x0, torch.where(visible, x1, x0), y0, torch.where(visible, y1, y0)], dim=-1)
        order = torch.argsort(depth, dim=1, stable=True)
    return Splats(depth, mean2d, conic, boxes.to(torch.int32), order)


def composite_torch(splats: Splats, opacities, colors, width: int, height: int,
                    render_mode: str = "RGB+ED") -> tuple[torch.Tensor, torch.Tensor]:
    """The pure-torch compositor (autograd-differentiable) behind ``backend="torch"``.

    It lists the (pixel, Gaussian) pairs inside each box, keeps those with alpha >= 1/255 and
    sigma >= 0, sorts them by pixel and then depth, and composites them front to back with the
    transmittance computed as exp(segmented cumsum(log1p(-alpha))) in float64.
    """
    depth, mean2d, conic = splats.depths, splats.means2d, splats.conics
    C, N = depth.shape
    dtype, device = mean2d.dtype, mean2d.device
    with torch.no_grad():
        x0, x1, y0, y1 = splats.boxes.long().unbind(-1)
        bw, bh = x1 - x0, y1 - y0
        counts = (bw * bh).reshape(-1)  # [C * N] pixels per (camera, Gaussian)
        owner = torch.repeat_interleave(torch.arange(C * N, device=device), counts)
        start = torch.cumsum(counts, 0) - counts
        local = torch.arange(int(counts.sum()), device=device) - start[owner]
        bw_o = bw.reshape(-1)[owner]
        px = x0.reshape(-1)[owner] + local % bw_o
        py = y0.reshape(-1)[owner] + local // bw_o
    cam_idx, g_idx = owner // N, owner % N
    d = torch.stack([px + 0.5, py + 0.5], dim=-1).to(dtype) - mean2d.reshape(-1, 2)[owner]
    A, B, Cc = conic.reshape(-1, 3)[owner].unbind(-1)
    sigma = 0.5 * (A * d[:, 0] ** 2 + Cc * d[:, 1] ** 2) + B * d[:, 0] * d[:, 1]
    alpha = (opacities[g_idx] * torch.exp(-sigma)).clamp_max(ALPHA_MAX)
    keep = ((alpha >= ALPHA_MIN) & (sigma >= 0)).detach()
    cam_idx, g_idx, px, py, alpha = cam_idx[keep], g_idx[keep], px[keep], py[keep], alpha[keep]
    pixel = (cam_idx * height + py) * width + px  # global pixel index
    with torch.no_grad():
        rank = torch.empty_like(splats.order)  # depth order of each Gaussian per camera
        rank.scatter_(1, splats.order, torch.arange(N, device=device).expand(C, N).contiguous())
        order = torch.argsort(pixel * N + rank[cam_idx, g_idx], stable=True)
    pixel, cam_idx, g_idx, alpha = pixel[order], cam_idx[order], g_idx[order], alpha[order]
    # Exclusive per-pixel cumulative log-transmittance.
    log1m = torch.log1p(-alpha.double())
    csum = torch.cumsum(log1m, 0)
    with torch.no_grad():
        first = torch.ones_like(pixel, dtype=torch.bool)
        first[1:] = pixel[1:] != pixel[:-1]
        seg_start = torch.cummax(torch.where(first, torch.arange(len(pixel), device=device), 0), 0).values
    before = csum - log1m - (csum[seg_start] - log1m[seg_start])  # sum over earlier pairs in pixel
    T = torch.exp(before)
    include = (T * (1 - alpha.double()) > T_MIN).detach()
    w = (alpha.double() * T * include).to(dtype)
    P = C * height * width
    rgb = torch.zeros((P, 3), dtype=dtype, device=device).index_add(0, pixel, w[:, None] * colors[g_idx])
    acc = torch.zeros((P,), dtype=dtype, device=device).index_add(0, pixel, w)
    out = [rgb]
    if render_mode == "RGB+ED":
        z = torch.zeros((P,), dtype=dtype, device=device).index_add(0, pixel, w * depth[cam_idx, g_idx])
        out.append((z / acc.clamp_min(1e-10))[:, None])
    colors_out = torch.cat(out, dim=-1).reshape(C, height, width, -1)
    return colors_out, acc.reshape(C, height, width, 1)
