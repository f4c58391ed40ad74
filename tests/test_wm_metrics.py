"""Forecast metrics and the photometric loss against closed forms, and frame resampling
against the full-resolution back-projection."""

import math

import pytest
import torch

from physmani_ms.world_model_eval import metrics
from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.losses import render_loss
from physmani_ms.world_model_eval.lpips import LPIPS
from synthetic_scene import TARGET_ID, RigidScene


def test_psnr_is_ten_log_of_the_inverse_mse():
    gt = torch.full((2, 4, 4, 3), 0.5)
    pred = gt.clone()
    pred[0, 0, 0, 0] += 0.4  # one value off by 0.4 among 96
    assert metrics.psnr(pred, gt) == pytest.approx(10 * math.log10(96 / 0.16))
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    mask[0, 0, :2] = True  # 2 pixels, 6 values, one of them off
    assert metrics.psnr(pred, gt, mask) == pytest.approx(10 * math.log10(6 / 0.16))
    assert math.isnan(metrics.psnr(pred, gt, torch.zeros_like(mask)))


def test_log_rmse_of_a_uniformly_scaled_depth_is_the_log_of_the_scale():
    depth = 0.5 + torch.rand(3, 8, 8)
    depth[0, 0, 0] = 0.0  # no return: left out
    assert metrics.log_rmse(depth * math.exp(0.1), depth) == pytest.approx(0.1, rel=1e-5)


def test_ssim_is_one_for_equal_images_and_falls_with_noise():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 32, 32, 3, generator=g)
    assert metrics.ssim(img, img) == pytest.approx(1.0, abs=1e-6)
    noisy = [metrics.ssim((img + s * torch.randn(img.shape, generator=g)).clamp(0, 1), img) for s in (0.05, 0.2)]
    assert 1.0 > noisy[0] > noisy[1]


def test_render_loss_is_zero_on_a_perfect_render_and_weighs_l1_by_one_minus_lambda():
    g = torch.Generator().manual_seed(1)
    rgb, depth = torch.rand(2, 24, 24, 3, generator=g), 0.5 + torch.rand(2, 24, 24, generator=g)
    assert float(render_loss(rgb, depth, rgb, depth)) == pytest.approx(0.0, abs=1e-6)
    # With lambda = 0 the loss is L1(rgb) + L1(depth / depth_scale).
    shifted = render_loss((rgb + 0.1).clamp(0, 1), depth + 0.2, rgb, depth, lambda_ssim=0.0, depth_scale=2.0)
    expected = float(((rgb + 0.1).clamp(0, 1) - rgb).abs().mean()) + 0.1
    assert float(shifted) == pytest.approx(expected, rel=1e-5)


def test_downsampled_frame_backprojects_onto_the_same_surfaces():
    """Resampling scales the intrinsics so that pixel centres stay consistent: the 2x-down
    target points lie where the full-resolution ones do (centres within half a coarse pixel)."""
    frame = RigidScene(size=48).frame(0.0)
    small = frame.downsample(2)
    assert small.size == (24, 24) and small.Ks[0, 0, 0] == pytest.approx(frame.Ks[0, 0, 0] / 2)
    full_pts = frame.backproject(frame.segmentation == TARGET_ID)[0]
    small_pts = small.backproject(small.segmentation == TARGET_ID)[0]
    assert float(torch.linalg.norm(metrics.target_centre(small_pts) - metrics.target_centre(full_pts))) < 0.01
    with pytest.raises(ValueError, match="does not divide"):
        frame.downsample(5)


def test_downsampled_depth_never_lies_between_two_bodies():
    """A block across an edge between a near body (id 7, 0.5 m) and a far wall (id 2, 3 m) takes
    the depth of the body its id names, not their mean (which would float a point in the air)."""
    depth = torch.full((1, 4, 4), 3.0)
    seg = torch.full((1, 4, 4), 2)
    depth[:, :, :1], seg[:, :, :1] = 0.5, 7  # column 0: the left half of the left blocks
    depth[:, 3, 3] = 0.0  # and a hole without a return
    frame = RGBDFrame(torch.zeros(1, 4, 4, 3), depth, torch.eye(4)[None], torch.eye(3)[None], seg)
    small = frame.downsample(2)
    assert small.segmentation[0].tolist() == [[7, 2], [7, 2]]
    assert small.depth[0].tolist() == [[0.5, 3.0], [0.5, 3.0]]


def _lpips_file(path):
    """A weights file in lpips' own key layout (scaling_layer.*), with non-negative linear
    heads as trained LPIPS has; random backbone weights, as no trained ones exist offline."""
    torch.manual_seed(0)
    state = LPIPS().state_dict()
    state = {("scaling_layer." + k if k in ("shift", "scale") else k): (v.abs() if k.startswith("lin") else v)
             for k, v in state.items()}
    torch.save(state, path)
    return path


def test_lpips_from_a_weights_file_is_a_distance(tmp_path):
    lpips = LPIPS.from_file(_lpips_file(tmp_path / "alex.pth"))
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 64, 64, 3, generator=g)
    other = torch.rand(2, 64, 64, 3, generator=g)
    torch.testing.assert_close(lpips(img, img), torch.zeros(2))
    torch.testing.assert_close(lpips(img, other), lpips(other, img))
    near = lpips(img, (img + 0.02 * torch.randn(img.shape, generator=g)).clamp(0, 1))
    far = lpips(img, (img + 0.3 * torch.randn(img.shape, generator=g)).clamp(0, 1))
    assert bool((near > 0).all()) and bool((far > near).all())


def test_a_wrong_lpips_file_is_one_clear_line(tmp_path):
    bad = tmp_path / "not_lpips.pth"
    torch.save({"conv.weight": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match=r"LPIPS weights file '.*not_lpips.pth' is not an lpips.LPIPS\(net='alex'\) state dict") as err:
        LPIPS.from_file(bad)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="missing.pth"):
        LPIPS.from_file(tmp_path / "missing.pth")
