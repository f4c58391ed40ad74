"""Drop Hoop's generalisation sets change one attribute and keep the rest of the seeded scene:
unseen colours (HSV ranges checked on the render material), a cube for the ball (its collision
shape), faster and wider motion (the simulated hoop's speed and reach, by finite differences of
its carrier's world position over 12 s of held steps)."""

import colorsys

import numpy as np
import pytest
import sapien
import torch

from conftest import make_env

ENV_ID = "PhysManiDropHoop-v1"
SEEDS = range(4)


def _scene(variant, seed, **kwargs):
    env = make_env(ENV_ID, variant=variant, **kwargs)
    env.reset(seed=seed)
    u = env.unwrapped
    times = torch.arange(0, 12, 0.01)
    offsets = torch.stack([u.fixture_offset_at(torch.tensor([float(t)]))[0][0] for t in times]).numpy()
    body = u.ball._objs[0]
    render = body.find_component_by_type(sapien.render.RenderBodyComponent) if u.scene.can_render() else None
    out = dict(ball=u.ball.pose.raw_pose[0].numpy(), offsets=offsets,
               shape=type(body.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent).collision_shapes[0]),
               color=np.array(render.render_shapes[0].material.base_color) if render else None)
    env.close()
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_color_and_shape_keep_the_scene(seed):
    base = _scene(None, seed, render_backend="cpu")
    color, shape = _scene("color", seed, render_backend="cpu"), _scene("shape", seed)
    for other in (color, shape):
        np.testing.assert_allclose(other["ball"], base["ball"], atol=1e-6)
        np.testing.assert_allclose(other["offsets"], base["offsets"], atol=1e-6)
    assert base["shape"] is sapien.physx.PhysxCollisionShapeSphere
    assert shape["shape"] is sapien.physx.PhysxCollisionShapeBox
    hue, sat, val = colorsys.rgb_to_hsv(*color["color"][:3])
    assert 60 <= 360 * hue <= 330 and 0.6 <= sat <= 1 and 0.6 <= val <= 1
    assert 360 * colorsys.rgb_to_hsv(*base["color"][:3])[0] < 30  # the training ball: orange


def _carrier_path(variant, seed, seconds=12.0) -> tuple[np.ndarray, float]:
    """The fixture carrier's world positions [T, 3] over ``seconds`` of held steps, and the step (s)."""
    env = make_env(ENV_ID, variant=variant)
    env.reset(seed=seed)
    u = env.unwrapped
    path = [u.fixture_carrier.pose.p[0].numpy().copy()]
    for _ in range(round(seconds / u.control_timestep)):
        env.step(torch.zeros(env.action_space.shape))
        path.append(u.fixture_carrier.pose.p[0].numpy().copy())
    dt = u.control_timestep
    env.close()
    return np.stack(path), dt


def test_motion_is_faster_and_wider_than_training():
    for seed in SEEDS:
        for variant, (lo, hi) in ((None, (0.06, 0.12)), ("motion", (0.12, 0.15))):
            offsets, dt = _carrier_path(variant, seed)
            speed = np.linalg.norm(np.diff(offsets, axis=0), axis=1) / dt
            assert lo - 1e-3 <= speed.max() <= hi + 1e-3, (seed, variant, speed.max())
            extent = np.linalg.norm(offsets - offsets.mean(axis=0), axis=1).max()
            assert extent >= (0.12 if variant else 0.06) - 1e-3


def test_unknown_variant_is_one_line():
    with pytest.raises(ValueError, match=r"^invalid variant 'size'; allowed: color, shape, motion or None$"):
        make_env(ENV_ID, variant="size")
