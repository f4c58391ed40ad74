"""The CPU rasterisers (``backend="native"`` and ``"torch"``) against an independent brute-force
per-pixel renderer, in outputs and gradients, and against a single Gaussian in closed form.

The reference imports nothing from the implementation. Its rotations come from Rodrigues'
formula on the quaternion's axis and angle (checked against scipy's ``Rotation``), its
projection from an autograd Jacobian of the pinhole map, its constants from gsplat's kernels
(``rasterize_to_pixels``: alpha = min(0.999, opacity * exp(-sigma)), pairs with alpha < 1/255
or sigma < 0 skipped, a pixel done, exclusively, once the transmittance would reach 1e-4), and it
composites each pixel with a sequential loop over depth-sorted Gaussians, in float64.
"""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model import native_rasterizer
from physmani_ms.world_model.rasterizer import rasterize, splat

W, H = 10, 8
ALPHA_MAX, ALPHA_MIN, T_MIN = 0.999, 1.0 / 255.0, 1e-4  # gsplat's values (module docstring)
BACKENDS = ("native", "torch")


def _scene(seed=0, opaque=False):
    """14 Gaussians in front of two cameras, plus the edge cases: two behind the cameras, two
    straddling the image border, two near-transparent (opacity near the 1/255 cut) and one above
    the 0.999 alpha clamp."""
    g = torch.Generator().manual_seed(seed)
    n = 14
    means = torch.cat([torch.rand(n, 2, generator=g) * 0.5 - 0.25, 0.6 + 0.4 * torch.rand(n, 1, generator=g)], 1)
    edge = torch.tensor([[0.05, 0.0, -0.3], [-0.1, 0.05, -0.2],  # behind both cameras
                         [0.55, 0.02, 0.9], [0.0, -0.44, 0.8],  # at the image border
                         [0.02, 0.03, 0.7], [-0.05, 0.02, 0.75],  # near-transparent
                         [0.65 * 0.5 / 9, 0.65 * 0.5 / 9, 0.65]])  # above the clamp, centred on a pixel
    means = torch.cat([means, edge])
    m = len(means)
    quats = torch.randn(m, 4, generator=g, dtype=torch.float64).float()
    scales = 0.02 + 0.06 * torch.rand(m, 3, generator=g)
    opacities = torch.full((n,), 0.99) if opaque else 0.2 + 0.75 * torch.rand(n, generator=g)
    opacities = torch.cat([opacities, torch.tensor([0.8, 0.8, 0.7, 0.7, 0.006, 0.02, 0.9995])])
    colors = torch.rand(m, 3, generator=g)
    # Two cameras: one on the z axis, one turned 20 deg about y and shifted.
    a = torch.tensor(0.35)
    view2 = torch.eye(4)
    view2[:3, :3] = torch.tensor([[torch.cos(a), 0, -torch.sin(a)], [0, 1, 0], [torch.sin(a), 0, torch.cos(a)]])
    view2[:3, 3] = torch.tensor([0.2, -0.05, 0.1])
    viewmats = torch.stack([torch.eye(4), view2])
    K = torch.tensor([[9.0, 0, W / 2], [0, 9.0, H / 2], [0, 0, 1]])
    return [means, quats, scales, opacities, colors], viewmats, torch.stack([K, K * torch.tensor([[1.1], [1.1], [1.0]])])


def _rotation(q):
    """Rotation matrix of a wxyz quaternion (any norm) by Rodrigues' formula."""
    w, v = q[0], q[1:]
    angle = 2 * torch.atan2(torch.linalg.norm(v), w)
    k = v / torch.linalg.norm(v)
    K = torch.stack([torch.stack([0 * k[0], -k[2], k[1]]), torch.stack([k[2], 0 * k[0], -k[0]]),
                     torch.stack([-k[1], k[0], 0 * k[0]])])
    return torch.eye(3, dtype=q.dtype) + torch.sin(angle) * K + (1 - torch.cos(angle)) * (K @ K)


def test_reference_rotation_is_scipys():
    quats = torch.randn(20, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ours = torch.stack([_rotation(q) for q in quats]).numpy()
    scipy = Rotation.from_quat(quats[:, [1, 2, 3, 0]].numpy()).as_matrix()  # scipy wants xyzw
    np.testing.assert_allclose(ours, scipy, atol=1e-12)


def _reference(means, quats, scales, opacities, colors, viewmats, Ks, eps2d=0.3):
    """Per pixel, per Gaussian: the same rendering equation, written independently."""
    rows = []
    for view, K in zip(viewmats, Ks):
        cam = means @ view[:3, :3].T + view[:3, 3]
        order = torch.argsort(cam[:, 2].detach(), stable=True)
        gauss = []
        for i in order.tolist():
            x, y, z = cam[i]
            if z <= 0.01:  # gsplat's near plane
                continue
            pinhole = lambda p: (K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2])  # noqa: E731
            mu2 = pinhole(cam[i])
            # The Jacobian is taken at the point pulled back to 1.3x the field of view (gsplat).
            lim = [(W - K[0, 2]) / K[0, 0] + 0.15 * W / K[0, 0], K[0, 2] / K[0, 0] + 0.15 * W / K[0, 0],
                   (H - K[1, 2]) / K[1, 1] + 0.15 * H / K[1, 1], K[1, 2] / K[1, 1] + 0.15 * H / K[1, 1]]
            pulled = torch.stack([z * torch.clamp(x / z, -lim[1], lim[0]), z * torch.clamp(y / z, -lim[3], lim[2]), z])
            J = torch.autograd.functional.jacobian(pinhole, pulled, create_graph=True)
            Rc = view[:3, :3] @ _rotation(quats[i])
            cov = J @ Rc @ torch.diag(scales[i] ** 2) @ Rc.T @ J.T + eps2d * torch.eye(2, dtype=means.dtype)
            with torch.no_grad():  # 3 sigma of the larger eigenvalue, its half-gap floored at sqrt(0.1)
                lo, hi = torch.linalg.eigvalsh(cov)
                lam = 0.5 * (lo + hi) + torch.clamp(0.5 * (hi - lo), min=0.1 ** 0.5)
                r = torch.ceil(3 * torch.sqrt(lam))
                box = ((mu2[0] - r).floor().clamp(0, W), (mu2[0] + r).ceil().clamp(0, W),
                       (mu2[1] - r).floor().clamp(0, H), (mu2[1] + r).ceil().clamp(0, H))
            gauss.append((i, mu2, torch.linalg.inv(cov), z, box))
        image = []
        for py in range(H):
            for px in range(W):
                T, rgb, acc, dep = 1.0, 0, 0, 0
                for i, mu2, inv, z, (x0, x1, y0, y1) in gauss:
                    if not (x0 <= px < x1 and y0 <= py < y1):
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
                rgb, acc, dep = (torch.as_tensor(v, dtype=means.dtype).expand(s) for v, s in ((rgb, 3), (acc, ()), (dep, ())))
                image.append(torch.cat([rgb, (dep / acc.clamp_min(1e-10))[None], acc[None]]))
        rows.append(torch.stack(image).reshape(H, W, 5))
    return torch.stack(rows)


def _render(params, viewmats, Ks, backend):
    colors, alphas = rasterize(*params, viewmats, Ks, W, H, render_mode="RGB+ED", backend=backend)
    return torch.cat([colors, alphas], -1)


def _grads(out, params):
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(9), dtype=torch.float64).to(out.dtype)
    return torch.autograd.grad((out * weights).sum(), params)


def _assert_grads_close(grads, ref_grads, rtol):
    """Every parameter's gradient within ``rtol`` of the reference's largest entry."""
    for name, g, r in zip(["means", "quats", "scales", "opacities", "colors"], grads, ref_grads):
        assert r.abs().max() > 0, name
        torch.testing.assert_close(g.double(), r.double(), rtol=rtol, atol=rtol * float(r.abs().max()), msg=name)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed,opaque", [(0, False), (1, False), (2, True)])
def test_cpu_rasterizer_matches_brute_force_outputs_and_gradients(backend, seed, opaque):
    params, viewmats, Ks = _scene(seed=seed, opaque=opaque)
    params = [p.clone().requires_grad_(True) for p in params]
    out = _render(params, viewmats, Ks, backend)
    ref_params = [p.detach().double().requires_grad_(True) for p in params]
    ref = _reference(*ref_params, viewmats.double(), Ks.double())
    assert out.shape == (2, H, W, 5)
    assert (ref[..., 4] > 0.05).float().mean() > 0.3  # the scene covers much of both views
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    _assert_grads_close(_grads(out, params), _grads(ref, ref_params), rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_matches_torch_path(dtype):
    """A denser scene than the reference can afford: 300 Gaussians, 3 cameras, 40x36 px (several
    16x16 tiles, partial tiles at the edges), in both float types."""
    g = torch.Generator().manual_seed(4)
    n = 300
    means = torch.cat([torch.rand(n, 2, generator=g) * 1.2 - 0.6, -0.1 + 1.3 * torch.rand(n, 1, generator=g)], 1)
    params = [means, torch.randn(n, 4, generator=g), 0.01 + 0.05 * torch.rand(n, 3, generator=g),
              0.002 + 0.9985 * torch.rand(n, generator=g), torch.rand(n, 3, generator=g)]
    params = [p.to(dtype).requires_grad_(True) for p in params]
    viewmats = torch.eye(4, dtype=dtype).repeat(3, 1, 1)
    viewmats[:, 0, 3] = torch.tensor([-0.1, 0.0, 0.1])
    Ks = torch.tensor([[30.0, 0, 20], [0, 30.0, 18], [0, 0, 1]], dtype=dtype).repeat(3, 1, 1)
    outs = {b: torch.cat(rasterize(*params, viewmats, Ks, 40, 36, backend=b), -1) for b in BACKENDS}
    assert (outs["torch"][..., 4] > 0.5).float().mean() > 0.5
    torch.testing.assert_close(outs["native"], outs["torch"], atol=1e-5, rtol=0)
    _assert_grads_close(_grads(outs["native"], params), _grads(outs["torch"], params), rtol=1e-4)


def test_native_projection_matches_torch_splat():
    """The C++ projection against the torch one (``splat``): the same pixel boxes and depth order,
    means, conics and depths to float32 precision, on the reference scene and a dense one."""
    for seed in (0, 1):
        params, viewmats, Ks = _scene(seed=seed)
        means, quats, scales = params[:3]
        ref = splat(means, quats, scales, viewmats, Ks, W, H)
        means2d, conics, depths, boxes, order = native_rasterizer.project(means, quats, scales, viewmats, Ks, W, H,
                                                                          0.01, 1e10, 0.3)
        assert torch.equal(boxes, ref.boxes) and torch.equal(order, ref.order)
        assert (boxes[..., 1] > boxes[..., 0]).sum() >= 20  # most Gaussians are seen
        torch.testing.assert_close(means2d, ref.means2d, atol=1e-5, rtol=1e-6)
        torch.testing.assert_close(depths, ref.depths, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(conics, ref.conics, atol=1e-6, rtol=1e-5)


def test_native_is_independent_of_thread_count():
    params, viewmats, Ks = _scene(seed=1)
    params = [p.clone().requires_grad_(True) for p in params]
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            out = _render(params, viewmats, Ks, "native")
            results.append((out, _grads(out, params)))
    finally:
        torch.set_num_threads(threads)
    (out1, grads1), (out3, grads3) = results
    assert torch.equal(out1, out3)
    assert all(torch.equal(a, b) for a, b in zip(grads1, grads3))


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_isotropic_gaussian_in_closed_form(backend):
    """A ball of std s at depth z on the optical axis: its 2D std is sqrt((f s / z)^2 + 0.3) px,
    alpha = opacity * exp(-r^2 / (2 sigma^2)) at r px from the centre, zero beyond the 3-sigma box,
    depth z wherever it is seen; d alpha / d opacity and d alpha / d s follow."""
    f, z, s, o = 12.0, 0.8, 0.1, 0.7
    size = 41  # the principal point at the centre of pixel 20
    sigma = np.sqrt((f * s / z) ** 2 + 0.3)
    means = torch.tensor([[0.0, 0.0, z]])
    quats = torch.tensor([[0.3, -0.5, 0.2, 0.8]])  # any rotation: the ball is isotropic
    scales = torch.full((1, 3), s, requires_grad=True)
    opacities = torch.tensor([o], requires_grad=True)
    colors = torch.tensor([[0.2, 0.5, 0.9]])
    K = torch.tensor([[[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]])
    rgbd, alpha = rasterize(means, quats, scales, opacities, colors, torch.eye(4)[None], K, size, size,
                            backend=backend)
    r = np.arange(size) - size // 2
    expected = o * np.exp(-(r[None, :] ** 2 + r[:, None] ** 2) / (2 * sigma**2))
    box = np.ceil(3 * np.sqrt(sigma**2 + 0.1 ** 0.5))  # half-width, from the floored eigenvalue gap
    inside = (np.abs(r[None, :]) <= box) & (np.abs(r[:, None]) <= box)  # the box spans centre +- box px
    expected = np.where(inside & (expected >= 1 / 255), expected, 0.0)
    got = alpha[0, ..., 0].detach().numpy()
    assert (np.abs(r) > box).any()  # the image reaches beyond the box
    np.testing.assert_allclose(got, expected, atol=1e-6)
    np.testing.assert_allclose(rgbd[0, ..., :3].detach().numpy(), expected[..., None] * colors.numpy(), atol=1e-6)
    np.testing.assert_allclose(rgbd[0, ..., 3].detach().numpy()[expected > 0], z, atol=1e-6)
    # One pixel k px right of the centre: alpha = o exp(-k^2 / (2 sigma^2)), sigma^2 = (f s / z)^2 + 0.3.
    k = 3
    pixel = alpha[0, size // 2, size // 2 + k, 0]
    v_o, v_s = torch.autograd.grad(pixel, [opacities, scales])
    falloff = np.exp(-k**2 / (2 * sigma**2))
    np.testing.assert_allclose(v_o.item(), falloff, rtol=1e-5)
    d_sigma2_ds = 2 * (f / z) ** 2 * s  # the three scales together, as the ball's one s
    np.testing.assert_allclose(v_s.sum().item(), o * falloff * k**2 / (2 * sigma**4) * d_sigma2_ds, rtol=1e-4)


def test_empty_view_renders_nothing():
    params, viewmats, Ks = _scene()
    params[0] = params[0] - torch.tensor([0.0, 0.0, 5.0])  # everything behind the cameras
    for backend in BACKENDS:
        colors, alphas = rasterize(*params, viewmats, Ks, W, H, render_mode="RGB", backend=backend)
        assert colors.shape == (2, H, W, 3) and not alphas.any() and not colors.any()


def test_bad_render_mode_and_backend():
    params, viewmats, Ks = _scene()
    with pytest.raises(ValueError, match="'D'.*RGB, RGB\\+ED"):
        rasterize(*params, viewmats, Ks, W, H, render_mode="D")
    with pytest.raises(ValueError, match="'cuda'.*gsplat, native, torch"):
        rasterize(*params, viewmats, Ks, W, H, backend="cuda")
    with pytest.raises(ValueError, match="'gsplat' cannot render cpu tensors; allowed: native, torch"):
        rasterize(*params, viewmats, Ks, W, H, backend="gsplat")


def test_missing_compiler_is_one_clear_line(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-compiler-physmani")
    with pytest.raises(native_rasterizer.NativeBuildError, match="'no-such-compiler-physmani' is not on PATH") as err:
        native_rasterizer.build()
    assert "\n" not in str(err.value) and "backend='torch'" in str(err.value)
