"""The ``world_model`` dynamics source: ManiSkill point-cloud frames against the RGB-D frames of
the same state, the feature cache against the world model run directly over the recorded
states, its resumption, and the closed loop's features against the world model over the
stepping env's own states."""

import copy
import json

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from mani_skill.trajectory.utils import index_dict

from conftest import copy_demos
from physmani_ms.config_overrides import apply_overrides
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.online import WorldModel

ENV_ID = "PhysManiPickCube-v1"
TINY = world_model_config("small", {"canonical.num_gaussians": 120, "canonical.densify_to": 120, "canonical.iters": 4,
                                    "canonical.densify_at": 4, "update.velocity_iters": 2, "update.refine_iters": 1,
                                    "update.views": 2, "image_size": 32})


@pytest.fixture(scope="module")
def dataset(pickcube_demos, tmp_path_factory):
    return copy_demos(pickcube_demos, tmp_path_factory, "wm_demos")


def _episode(task_dir, name):
    """The recorded env states of every step, the keypose steps and the episode seed."""
    seed = next(e["episode_seed"] for e in json.loads((task_dir / "trajectory.json").read_text())["episodes"]
                if f"traj_{e['episode_id']}" == name)
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        states = f[name]["env_states"]
        count = len(f[name]["actions"]) + 1
        return [index_dict(states, i) for i in range(count)], f[name]["keyposes"]["step"][:], seed


def _batch_of_one(value):
    return {k: _batch_of_one(v) for k, v in value.items()} if isinstance(value, dict) else np.asarray(value)[None]


def _set(env, state):
    env.unwrapped.set_state_dict(_batch_of_one(state))


def _world_model_run(frames_by_step, record_at):
    """The reference: WorldModel fitted at step 0, updated at step * 0.05 s on every later frame."""
    model = WorldModel(TINY)
    out = {}
    for step, frame in enumerate(frames_by_step):
        if step == 0:
            model.fit_canonical(frame)
        else:
            model.update(frame, step * 0.05)
        if step in record_at:
            out[step] = model.velocity_components()
    return out


def test_a_pointcloud_frame_is_the_rgbd_frame_of_the_same_state(dataset):
    states, _, _ = _episode(dataset / ENV_ID, "traj_0")
    envs = {mode: gym.make(ENV_ID, obs_mode=mode) for mode in ("pointcloud", "rgb+depth+segmentation")}
    try:
        frames = {}
        for mode, env in envs.items():
            env.reset(seed=0)
            _set(env, states[10])
            obs = env.unwrapped.get_obs()
            frames[mode] = (RGBDFrame.from_maniskill_pointcloud(obs) if mode == "pointcloud"
                            else RGBDFrame.from_maniskill_obs(obs, cameras=tuple(obs["sensor_param"])))
    finally:
        for env in envs.values():
            env.close()
    cloud, rgbd = frames["pointcloud"], frames["rgb+depth+segmentation"]
    torch.testing.assert_close(cloud.viewmats, rgbd.viewmats)
    torch.testing.assert_close(cloud.Ks, rgbd.Ks)
    assert torch.equal(cloud.rgb, rgbd.rgb) and torch.equal(cloud.segmentation, rgbd.segmentation)
    hit = rgbd.depth > 0
    assert torch.equal(cloud.depth > 0, hit) and hit.float().mean() > 0.5
    assert float((cloud.depth - rgbd.depth)[hit].abs().max()) <= 0.0006  # the RGB-D depth is in whole mm


def test_the_cache_is_the_world_model_over_the_recorded_states_and_resumes(dataset):
    from physmani_ms.policy.features import load_features, world_model_dir, write_world_model_features

    task_dir = dataset / ENV_ID
    costs = write_world_model_features(task_dir, TINY, [0], progress=False)
    assert [c["episode"] for c in costs] == ["traj_0"]
    states, keyposes, seed = _episode(task_dir, "traj_0")
    needed = sorted(s for s in {0, *keyposes.tolist()} if s < len(states) - 1)  # the frames before the last step
    assert costs[0]["updates"] == needed[-1]
    env = gym.make(ENV_ID, obs_mode="pointcloud")
    try:
        env.reset(seed=seed)
        frames = []
        for state in states[:needed[-1] + 1]:
            _set(env, state)
            frames.append(RGBDFrame.from_maniskill_pointcloud(env.unwrapped.get_obs()))
    finally:
        env.close()
    reference = _world_model_run(frames, set(needed))
    for step in needed:
        gaussians, components = load_features(task_dir, "traj_0", step, "world_model", TINY)
        torch.testing.assert_close(gaussians, reference[step][0].float(), rtol=0, atol=1e-5)
        torch.testing.assert_close(components, reference[step][1].float(), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="no traj_0"):
        load_features(task_dir, "traj_0", next(s for s in range(1, 1000) if s not in needed), "world_model", TINY)

    first = world_model_dir(task_dir, TINY) / "traj_0.h5"
    stamp = first.stat().st_mtime_ns
    assert [c["episode"] for c in write_world_model_features(task_dir, TINY, [0, 1], progress=False)] == ["traj_1"]
    assert first.stat().st_mtime_ns == stamp  # resumed: the cached episode is kept
    other = apply_overrides(TINY, {"update.velocity_iters": 3})  # another config: its own folder, nothing reused
    assert world_model_dir(task_dir, other) != world_model_dir(task_dir, TINY)
    assert not world_model_dir(task_dir, other).exists()


@pytest.mark.parametrize("config", [world_model_config("paper"), TINY], ids=["paper", "small with settings"])
def test_missing_world_model_features_name_the_command(dataset, config):
    """The one-line error names the wm-features command whose flags give back this very config."""
    import shlex

    from physmani_ms.world_model.config import world_model_from_flags
    from physmani_ms.policy.features import load_features

    with pytest.raises(ValueError, match=r"^no world-model features .*; run physmani-ms wm-features --data") as err:
        load_features(dataset / ENV_ID, "traj_2", 0, "world_model", config)  # the cache test computes traj_0, traj_1
    assert "\n" not in str(err.value)
    words = shlex.split(str(err.value).split("; run ", 1)[1])
    preset = words[words.index("--world-model-preset") + 1]
    pairs = words[words.index("--world-model-set") + 1:] if "--world-model-set" in words else []
    assert world_model_from_flags(preset, pairs) == config


def test_the_closed_loop_feeds_the_world_model_every_frame(tmp_path):
    """A world_model checkpoint in the closed loop: the Gaussians and components it is given at
    each query are those of a world model run over every one of the stepping env's states since
    reset (rendered in a fresh point-cloud env), and the update runs at every step."""
    from physmani_ms.eval.closed_loop import run_closed_loop
    from physmani_ms.eval.latency import Latency
    from physmani_ms.eval.policies import CheckpointPolicy
    from physmani_ms.policy.config import policy_config
    from physmani_ms.policy.model import ActionPolicy

    config = policy_config("small", dim=12, heads=2, encoder_widths=(8, 8, 8), dynamics="world_model", world_model=TINY)
    torch.save(dict(config=config.to_dict(), model=ActionPolicy(config).state_dict(), tasks=[ENV_ID]),
               tmp_path / "policy.pt")
    policy = CheckpointPolicy(str(tmp_path / "policy.pt"), ENV_ID)
    states, queries = [], []
    observe, select = policy.observe, policy.model.select_action_with_context

    def recording_observe(task, obs, step):
        states.append((step, copy.deepcopy(task.get_state_dict())))
        observe(task, obs, step)

    def recording_select(obs, instructions, generator=None):
        queries.append((states[-1][0], obs.gaussians[0].clone(), obs.components[0].clone()))
        return select(obs, instructions, generator)

    policy.observe, policy.model.select_action_with_context = recording_observe, recording_select
    env = gym.make(ENV_ID, obs_mode="state", control_mode="pd_joint_pos", render_backend="none", max_episode_steps=7)
    observer = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos", max_episode_steps=7)
    try:
        run_closed_loop(env, policy, ENV_ID, [3], 3, Latency.parse("0"), observer)
    finally:
        env.close()
        observer.close()
    assert [s for s, _ in states] == list(range(7)) and queries[0][0] == 0 and len(queries) >= 2
    reference_env = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        reference_env.reset(seed=3)
        frames = []
        for _, state in states:
            reference_env.unwrapped.set_state_dict(state)
            frames.append(RGBDFrame.from_maniskill_pointcloud(reference_env.unwrapped.get_obs()))
    finally:
        reference_env.close()
    reference = _world_model_run(frames, {q[0] for q in queries})
    for step, gaussians, components in queries:
        torch.testing.assert_close(gaussians, reference[step][0].float(), rtol=0, atol=1e-5)
        torch.testing.assert_close(components, reference[step][1].float(), rtol=0, atol=1e-5)


def test_known_robot_poses_reach_the_closed_loops_world_model(tmp_path):
    """``eval --world-model-set known_poses=true`` over a world_model checkpoint: the loop's world
    model takes the robot's link poses from the env at every frame, so the links' Gaussians (by
    their segmentation ids in the observation) report no velocity, and the rest of the scene does."""
    from physmani_ms.eval.policies import make_policy
    from physmani_ms.eval.settings import EvalSettings
    from physmani_ms.policy.config import policy_config
    from physmani_ms.policy.model import ActionPolicy

    config = policy_config("small", dim=12, heads=2, encoder_widths=(8, 8, 8), dynamics="world_model", world_model=TINY)
    torch.save(dict(config=config.to_dict(), model=ActionPolicy(config).state_dict(), tasks=[ENV_ID]),
               tmp_path / "policy.pt")
    settings = EvalSettings(policy=str(tmp_path / "policy.pt"), world_model_set=("known_poses=true",))
    policy = make_policy(settings.policy, ENV_ID, world_model=settings.world_model)
    assert policy.world_model == apply_overrides(TINY, {"known_poses": True})
    env = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        obs, _ = env.reset(seed=2)
        policy.reset([2], ENV_ID)
        for step in range(3):
            policy.observe(env.unwrapped, obs, step)
            obs, *_ = env.step(torch.as_tensor(env.unwrapped.agent.robot.get_qpos()[:, :8]))
        links = {int(link.per_scene_id[0]) for link in env.unwrapped.agent.robot.links}
    finally:
        env.close()
    model = policy.world_models[0].model
    on_links = torch.isin(model.gaussians.labels.cpu(), torch.tensor(sorted(links)))
    assert 0 < int(on_links.sum()) < len(on_links)
    _, components = policy.world_models[0].features()
    assert torch.equal(components[on_links], torch.zeros_like(components[on_links]))
    assert float(components[~on_links].abs().max()) > 0
