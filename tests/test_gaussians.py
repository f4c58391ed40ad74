"""Gaussians initialised from a real ManiSkill RGB-D frame: geometry and a consistent render."""

import math

import pytest
import torch

from conftest import make_env
from physmani_ms.world_model.gaussians import INIT_SCALE, Gaussians, RGBDFrame
from physmani_ms.world_model.rasterizer import rasterize


@pytest.fixture(scope="module")
def frame_and_seg():
    env = make_env("PhysManiPickCube-v1", obs_mode="rgb+depth+segmentation", sensor_configs=dict(width=48, height=48))
    try:
        obs, _ = env.reset(seed=0)
        table_id = int(env.unwrapped.table_scene.table.per_scene_id[0])
        seg = torch.stack([obs["sensor_data"][c]["segmentation"][0, ..., 0] for c in obs["sensor_data"]])
        return RGBDFrame.from_maniskill_obs(obs), seg == table_id
    finally:
        env.close()


def test_backprojected_table_pixels_lie_on_the_table_top(frame_and_seg):
    """The table's top is the plane z = 0 in ManiSkill's table scene."""
    frame, table = frame_and_seg
    frame_table = RGBDFrame(frame.rgb, frame.depth * table, frame.viewmats, frame.Ks)
    points, _, _ = frame_table.backproject()
    assert len(points) > 500
    assert points[:, 2].abs().median() < 0.005


def test_initialisation_follows_the_paper(frame_and_seg):
    frame, _ = frame_and_seg
    g = Gaussians.from_frame(frame, 800, generator=torch.Generator().manual_seed(0))
    assert len(g) == 800
    torch.testing.assert_close(g.scales, torch.full((800, 3), INIT_SCALE))
    torch.testing.assert_close(g.quats.detach(), torch.tensor([[1.0, 0, 0, 0]]).expand(800, 4))
    assert torch.allclose(g.opacities, torch.full((800,), 0.99))
    points, colors, _ = frame.backproject()
    # Every mean is one of the back-projected points, with that pixel's colour.
    d = torch.cdist(g.means.detach(), points, compute_mode="donot_use_mm_for_euclid_dist")
    nearest = d.argmin(1)
    assert d.min(1).values.max() < 1e-6
    torch.testing.assert_close(g.colors.detach(), colors[nearest])


def test_gaussians_at_every_depth_point_render_the_simulators_depth(frame_and_seg):
    """End to end against SAPIEN's own depth: one small Gaussian per back-projected pixel,
    rendered from the same cameras, gives back the observed depth and colour. (At the paper's
    4 cm initial scale, splats of nearer surface points cover farther pixels on oblique views,
    which the canonical optimisation then removes.)"""
    frame, _ = frame_and_seg
    points, _, _ = frame.backproject()
    g = Gaussians.from_frame(frame, len(points))
    with torch.no_grad():
        g.log_scales.fill_(math.log(0.004))
    _, H, W = frame.depth.shape
    colors, alphas = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, frame.viewmats, frame.Ks, W, H)
    near = (frame.depth > 0) & (frame.depth < 2.0)  # the table top, its objects and the robot
    covered = near & (alphas[..., 0] > 0.5)
    assert covered.sum() > 0.95 * near.sum()
    assert (colors[..., 3] - frame.depth)[covered].abs().median() < 0.02
    assert (colors[..., :3] - frame.rgb)[covered].abs().mean() < 0.1


def test_empty_frame_is_a_clear_error(frame_and_seg):
    frame, _ = frame_and_seg
    empty = RGBDFrame(frame.rgb, torch.zeros_like(frame.depth), frame.viewmats, frame.Ks)
    with pytest.raises(ValueError, match="no depth returns"):
        Gaussians.from_frame(empty, 10)
