"""The CPU rasteriser against an independent brute-force per-pixel renderer, in outputs and
gradients. The reference projects with an autograd Jacobian of the pinhole map and composites
each pixel with a sequential loop over depth-sorted Gaussians."""

import pytest
import torch

from physmani_ms.world_model.rasterizer import ALPHA_MAX, ALPHA_MIN, T_MIN, quat_to_rotmat, rasterize

W, H = 10, 8


def _scene(n=14, seed=0, opaque=False):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([torch.rand(n, 2, generator=g) * 0.5 - 0.25, 0.6 + 0.4 * torch.rand(n, 1, generator=g)], 1)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64).float()
    scales = 0.02 + 0.06 * torch.rand(n, 3, generator=g)
    opacities = torch.full((n,), 0.99) if opaque else 0.2 + 0.75 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    # Two cameras: one on the z axis, one turned 20 deg about y and shifted.
    a = torch.tensor(0.35)
    view2 = torch.eye(4)
    view2[:3, :3] = torch.tensor([[torch.cos(a), 0, -torch.sin(a)], [0, 1, 0], [torch.sin(a), 0, torch.cos(a)]])
    view2[:3, 3] = torch.tensor([0.2, -0.05, 0.1])
    viewmats = torch.stack([torch.eye(4), view2])
    K = torch.tensor([[9.0, 0, W / 2], [0, 9.0, H / 2], [0, 0, 1]])
    return [means, quats, scales, opacities, colors], viewmats, torch.stack([K, K * torch.tensor([[1.1], [1.1], [1.0]])])


def _reference(means, quats, scales, opacities, colors, viewmats, Ks, eps2d=0.3):
    """Per pixel, per Gaussian: the same rendering equation, written independently."""
    rows = []
    for view, K in zip(viewmats, Ks):
        cam = means @ view[:3, :3].T + view[:3, 3]
        order = torch.argsort(cam[:, 2].detach(), stable=True)
        rot = quat_to_rotmat(quats)
        gauss = []
        for i in order.tolist():
            pinhole = lambda x: (K[:2, :2] @ (x[:2] / x[2]) + K[:2, 2])  # noqa: E731
            mu2 = pinhole(cam[i])
            # The Jacobian is taken at the point pulled back to 1.3x the field of view (gsplat).
            x, y, z = cam[i]
            lim = [(W - K[0, 2]) / K[0, 0] + 0.15 * W / K[0, 0], K[0, 2] / K[0, 0] + 0.15 * W / K[0, 0],
                   (H - K[1, 2]) / K[1, 1] + 0.15 * H / K[1, 1], K[1, 2] / K[1, 1] + 0.15 * H / K[1, 1]]
            pulled = torch.stack([z * torch.clamp(x / z, -lim[1], lim[0]), z * torch.clamp(y / z, -lim[3], lim[2]), z])
            J = torch.autograd.functional.jacobian(pinhole, pulled, create_graph=True)
            Rc = view[:3, :3] @ rot[i]
            cov = J @ Rc @ torch.diag(scales[i] ** 2) @ Rc.T @ J.T + eps2d * torch.eye(2)
            with torch.no_grad():
                lam = torch.linalg.eigvalsh(cov).max()
                r = torch.ceil(3 * torch.sqrt(lam))
                box = ((mu2[0] - r).floor().clamp(0, W), (mu2[0] + r).ceil().clamp(0, W),
                       (mu2[1] - r).floor().clamp(0, H), (mu2[1] + r).ceil().clamp(0, H))
            gauss.append((i, mu2, torch.linalg.inv(cov), cam[i, 2], box))
        image = []
        for py in range(H):
            for px in range(W):
                T, rgb, acc, dep = 1.0, torch.zeros(3), torch.zeros(()), torch.zeros(())
                for i, mu2, inv, z, (x0, x1, y0, y1) in gauss:
                    if not (x0 <= px < x1 and y0 <= py < y1) or z <= 0.01:
                        continue
                    d = torch.stack([px + 0.5 - mu2[0], py + 0.5 - mu2[1]])
                    sigma = 0.5 * d @ inv @ d
                    alpha = torch.clamp(opacities[i] * torch.exp(-sigma), max=ALPHA_MAX)
                    if sigma < 0 or alpha < ALPHA_MIN:
                        continue
                    if T * (1 - float(alpha.detach())) <= T_MIN:
                        break
                    rgb = rgb + T * alpha * colors[i]
                    acc = acc + T * alpha
                    dep = dep + T * alpha * z
                    T = T * (1 - alpha)
                image.append(torch.cat([rgb, (dep / acc.clamp_min(1e-10))[None], acc[None]]))
        rows.append(torch.stack(image).reshape(H, W, 5))
    return torch.stack(rows)


@pytest.mark.parametrize("seed,opaque", [(0, False), (1, False), (2, True)])
def test_cpu_rasterizer_matches_brute_force_outputs_and_gradients(seed, opaque):
    params, viewmats, Ks = _scene(seed=seed, opaque=opaque)
    params = [p.clone().requires_grad_(True) for p in params]
    colors, alphas = rasterize(*params, viewmats, Ks, W, H, render_mode="RGB+ED")
    out = torch.cat([colors, alphas], -1)
    ref = _reference(*params, viewmats, Ks)
    assert out.shape == (2, H, W, 5)
    assert (ref[..., 4] > 0.05).float().mean() > 0.3  # the scene covers much of both views
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-4)
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(9))
    grads = torch.autograd.grad((out * weights).sum(), params)
    ref_grads = torch.autograd.grad((ref * weights).sum(), params)
    for name, g, r in zip(["means", "quats", "scales", "opacities", "colors"], grads, ref_grads):
        assert r.abs().max() > 0, name
        torch.testing.assert_close(g, r, atol=2e-4, rtol=1e-3, msg=name)


def test_empty_view_renders_nothing():
    params, viewmats, Ks = _scene()
    params[0] = params[0] - torch.tensor([0.0, 0.0, 5.0])  # everything behind the cameras
    colors, alphas = rasterize(*params, viewmats, Ks, W, H, render_mode="RGB")
    assert colors.shape == (2, H, W, 3) and not alphas.any() and not colors.any()


def test_bad_render_mode():
    params, viewmats, Ks = _scene()
    with pytest.raises(ValueError, match="'D'.*RGB, RGB\\+ED"):
        rasterize(*params, viewmats, Ks, W, H, render_mode="D")
