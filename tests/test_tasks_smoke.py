"""Every env id resets and steps in the state and rgbd modes, with the documented obs layout."""

import pytest
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

from conftest import NORMAL_IDS, hold_action
from physmani_ms.tasks import ALL_ENV_IDS
from physmani_ms.tasks.base import CAMERA_NAMES


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_state_mode(env_factory, env_id):
    env = env_factory(env_id, obs_mode="state")
    obs, info = env.reset(seed=0)
    assert obs.ndim == 2 and obs.shape[0] == 1 and torch.isfinite(obs).all()
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert torch.isfinite(obs).all()
    assert info["success"].shape == (1,) and info["success"].dtype == torch.bool
    assert int(info["elapsed_steps"][0]) == 3


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_state_dict_has_target_pose_and_velocity(env_factory, env_id):
    env = env_factory(env_id, obs_mode="state_dict")
    env.reset(seed=0)
    obs, *_ = env.step(hold_action(env))
    extra = obs["extra"]
    target = env.unwrapped.moving_target
    torch.testing.assert_close(extra["target_pose"], target.pose.raw_pose)
    torch.testing.assert_close(extra["target_linear_velocity"], target.linear_velocity)
    assert extra["target_angular_velocity"].shape == (1, 3)


def test_a_high_variant_differs_from_its_task_only_in_speed():
    """What holds for a task's cameras holds for its High variant: the variant's class is the
    task's with ``default_speed_scale`` alone changed (so the rendering tests take the normal ids)."""
    for env_id in ALL_ENV_IDS:
        if "High-v1" not in env_id:
            continue
        high = REGISTERED_ENVS[env_id].cls
        normal = REGISTERED_ENVS[env_id.replace("High-v1", "-v1")].cls
        assert high.__bases__ == (normal,)
        assert {k for k in vars(high) if not k.startswith("__")} == {"default_speed_scale"}
        assert high.default_speed_scale > normal.default_speed_scale


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_rgbd_mode(env_factory, env_id):
    env = env_factory(env_id, obs_mode="rgbd")
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(hold_action(env))
    assert set(obs["sensor_data"]) == set(CAMERA_NAMES)
    for cam in CAMERA_NAMES:
        rgb, depth = obs["sensor_data"][cam]["rgb"], obs["sensor_data"][cam]["depth"]
        assert rgb.shape == (1, 128, 128, 3) and rgb.dtype == torch.uint8
        assert depth.shape == (1, 128, 128, 1) and depth.dtype == torch.int16
        assert (depth > 0).float().mean() > 0.5  # the table fills most of every view
        params = obs["sensor_param"][cam]
        assert params["intrinsic_cv"].shape == (1, 3, 3)
        assert params["extrinsic_cv"].shape == (1, 3, 4)


def test_camera_resolution_is_configurable(env_factory):
    env = env_factory(NORMAL_IDS[0], obs_mode="rgbd", sensor_configs=dict(width=64, height=48))
    obs, _ = env.reset(seed=0)
    for cam in CAMERA_NAMES:
        assert obs["sensor_data"][cam]["rgb"].shape == (1, 48, 64, 3)


def _target_points(obs, cam: str, seg_id: int) -> torch.Tensor:
    """World points [N, 3] of the pixels labelled ``seg_id``, back-projected through depth."""
    seg = obs["sensor_data"][cam]["segmentation"][0, ..., 0]
    v, u = torch.nonzero(seg == seg_id, as_tuple=True)
    z = obs["sensor_data"][cam]["depth"][0, v, u, 0].float() / 1000.0
    K = obs["sensor_param"][cam]["intrinsic_cv"][0]
    extrinsic = torch.cat([obs["sensor_param"][cam]["extrinsic_cv"][0], torch.tensor([[0, 0, 0, 1.0]])])
    cam_pts = torch.stack([(u + 0.5 - K[0, 2]) * z / K[0, 0], (v + 0.5 - K[1, 2]) * z / K[1, 1], z, torch.ones_like(z)], 1)
    return (torch.linalg.inv(extrinsic) @ cam_pts.T).T[:, :3]


@pytest.mark.parametrize("env_id", NORMAL_IDS)
def test_moving_target_segmentation_id_tracks_the_target(env_factory, env_id):
    """The target's per-scene id labels pixels in at least two cameras, and the back-projected
    centroid of those pixels moves with the target over 1 s. The 20 held steps run in a state env
    of the same seed; the camera env renders its reset and, set to it, the state after them."""
    env = env_factory(env_id, obs_mode="rgb+depth+segmentation")
    stepper = env_factory(env_id)
    obs0, _ = env.reset(seed=0)
    stepper.reset(seed=0)
    seg_id = int(env.unwrapped.moving_target.per_scene_id[0])
    target = stepper.unwrapped.moving_target
    p0 = target.pose.p[0].clone()
    for _ in range(20):
        stepper.step(hold_action(stepper))
    moved = target.pose.p[0] - p0
    env.unwrapped.set_state_dict(stepper.unwrapped.get_state_dict())
    obs1 = env.unwrapped.get_obs()
    torch.testing.assert_close(env.unwrapped.moving_target.pose.p[0], target.pose.p[0])
    assert torch.linalg.norm(moved) > 0.02
    counts = {cam: min(len(_target_points(o, cam, seg_id)) for o in (obs0, obs1)) for cam in CAMERA_NAMES}
    assert sum(n >= 5 for n in counts.values()) >= 2, counts
    cam = max(counts, key=counts.get)
    shift = _target_points(obs1, cam, seg_id).mean(0) - _target_points(obs0, cam, seg_id).mean(0)
    assert torch.linalg.norm(shift - moved) < 0.3 * torch.linalg.norm(moved) + 0.01, (cam, shift, moved)


def test_all_panda_control_modes(env_factory):
    env_id = NORMAL_IDS[0]
    modes = env_factory(env_id).unwrapped.agent.supported_control_modes
    assert "pd_joint_pos" in modes and len(modes) >= 5
    for mode in modes:
        env = env_factory(env_id, control_mode=mode)
        env.reset(seed=1)
        start = env.unwrapped.fixture_carrier.pose.p.clone()
        for _ in range(5):
            obs, *_ = env.step(env.action_space.sample())
        assert torch.isfinite(obs).all(), mode
        assert torch.linalg.norm(env.unwrapped.fixture_carrier.pose.p - start) > 0.01, mode
