"""Demo datasets: collect -> replay gives the same states and success; an interrupted and
resumed collection writes the same files; replayed observations equal live ones; the reader's
samples agree with the expert's keyposes; broken files get a one-line error naming them."""

import json
import re
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from mani_skill.trajectory.utils import index_dict

from conftest import copy_demos
from physmani_ms.cli import main
from physmani_ms.data import collect as collect_module
from physmani_ms.data.collect import collect, split_seeds
from physmani_ms.data.dataset import DemoDataset, task_dirs, validate_task
from physmani_ms.data.observations import frame_from_obs, make_render_env
from physmani_ms.tasks.envs import make_task_env

ENV_ID = "PhysManiPickCube-v1"
CUBE_HALF_SIZE = 0.02  # m, PickCubeEnv.cube_half_size
NUM = 3


@pytest.fixture(scope="module")
def dataset(pickcube_demos, tmp_path_factory):
    return copy_demos(pickcube_demos, tmp_path_factory, "demos")


def _h5_tree(path):
    """Every dataset of an HDF5 file, by name, as a numpy array."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_files_are_maniskill_trajectories_with_keyposes(dataset):
    task_dir = dataset / ENV_ID
    meta = json.loads((task_dir / "trajectory.json").read_text())
    assert meta["env_info"]["env_id"] == ENV_ID and meta["env_info"]["env_kwargs"]["obs_mode"] == "state"
    assert [ep["episode_id"] for ep in meta["episodes"]] == list(range(NUM))
    assert all(ep["success"] and ep["instruction"] for ep in meta["episodes"])
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        for ep in meta["episodes"]:
            traj = f[f"traj_{ep['episode_id']}"]
            assert traj["actions"].shape == (ep["elapsed_steps"], 8)
            assert traj["keyposes/tcp_pose"].shape == (ep["num_keyposes"], 7)
            assert np.all(np.diff(traj["keyposes/step"][:]) > 0)


def test_replaying_actions_reaches_the_recorded_states_and_success(dataset):
    """Independent of the recorder: reset a fresh env with the episode's seed, step its actions,
    compare. (Fresh, because PhysX's CPU scene keeps contact state across resets, so an episode
    replayed after another one drifts by millimetres.)"""
    task_dir = dataset / ENV_ID
    meta = json.loads((task_dir / "trajectory.json").read_text())
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        for ep in meta["episodes"]:
            traj = f[f"traj_{ep['episode_id']}"]
            env = make_task_env(ENV_ID)
            env.reset(seed=ep["episode_seed"])
            for action in traj["actions"][:]:
                *_, info = env.step(action)
            final = index_dict(traj["env_states"], -1)
            state = env.unwrapped.get_state_dict()
            for name, value in final["actors"].items():
                np.testing.assert_allclose(state["actors"][name][0].numpy(), value, atol=1e-4)
            for name, value in final["articulations"].items():
                np.testing.assert_allclose(state["articulations"][name][0].numpy(), value, atol=1e-4)
            assert bool(info["success"][0]) == bool(traj["success"][-1]) is True
            env.close()


def replay_tool(traj_path, *flags, count: int = NUM) -> int:
    """Run ManiSkill's ``replay_trajectory`` on the first ``count`` demos of ``traj_path``; the number
    it saved, read from its ``K/N=P% demos saved`` summary (N checked against ``count``)."""
    limit = ["--count", str(count)] if count < NUM else []
    run = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                          str(traj_path), *limit, *flags], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = re.search(r"Replayed (\d+) episodes, (\d+)/(\d+)=[\d.]+% demos saved", run.stdout + run.stderr)
    assert summary and int(summary[1]) == int(summary[3]) == count, (run.stdout + run.stderr)[-2000:]
    return int(summary[2])


def test_maniskill_replay_tool_reproduces_the_success(dataset):
    assert replay_tool(dataset / ENV_ID / "trajectory.h5", "--use-env-states") == NUM


def test_maniskill_replay_tool_converts_to_rendered_obs_modes(dataset, tmp_path):
    """``-o pointcloud`` (replaying the actions) and ``-o rgbd --use-env-states`` save the first demo
    (``--count 1``; every demo converts, as the success replay above shows), with the requested
    observations: the rgbd frames equal the ones ``observations.h5`` rendered,
    and the target's points of the point cloud lie on the recorded target."""
    task_dir = tmp_path / ENV_ID
    shutil.copytree(dataset / ENV_ID, task_dir)
    assert replay_tool(task_dir / "trajectory.h5", "-o", "pointcloud", "--save-traj", count=1) == 1
    assert replay_tool(task_dir / "trajectory.h5", "-o", "rgbd", "--use-env-states", "--save-traj", count=1) == 1
    with h5py.File(task_dir / "observations.h5", "r") as f:
        rendered = f["traj_0"]
        steps, target_id = rendered["step"][:], int(rendered.attrs["target_id"])
        rgb, depth, target_pose = rendered["rgb"][:], rendered["depth"][:], rendered["target_pose"][:]
        cameras = list(rendered.attrs["cameras"])
    with h5py.File(task_dir / "trajectory.rgbd.pd_joint_pos.physx_cpu.h5", "r") as f:
        sensors = f["traj_0/obs/sensor_data"]
        for c, camera in enumerate(cameras):
            frames = sensors[camera]["rgb"][:][steps]
            assert np.abs(frames.astype(int) - rgb[:, c]).mean() < 1.0, camera
            frames = sensors[camera]["depth"][:][steps, ..., 0]
            assert np.median(np.abs(frames.astype(int) - depth[:, c])) <= 1, camera
    with h5py.File(task_dir / "trajectory.pointcloud.pd_joint_pos.physx_cpu.h5", "r") as f:
        cloud = f["traj_0/obs/pointcloud"]
        xyzw, segmentation = cloud["xyzw"][:][steps], cloud["segmentation"][:][steps, :, 0]
        assert cloud["rgb"].shape == cloud["xyzw"].shape[:2] + (3,)
    for frame in range(len(steps)):
        on_target = (segmentation[frame] == target_id) & (xyzw[frame, :, 3] > 0)
        assert on_target.sum() > 20
        # The points of the cube (half size 2 cm) lie on its surface at the recorded pose of that
        # very step: inside its box, in its own frame, to 1.5 mm (a step off moves it mm), and
        # each on a face of it.
        pose = target_pose[frame]
        local = Rotation.from_quat(pose[[4, 5, 6, 3]]).inv().apply(xyzw[frame, on_target, :3] - pose[:3])
        assert np.abs(local).max() < CUBE_HALF_SIZE + 0.0015, (frame, np.abs(local).max())
        assert np.quantile(CUBE_HALF_SIZE - np.abs(local).max(1), 0.99) < 0.0015, frame


def test_maniskill_replay_tool_converts_to_ee_delta_pose(dataset, tmp_path):
    """A different controller does not replay exactly; ManiSkill keeps the demos that still
    succeed. At least one of the three does, and its actions are pd_ee_delta_pose's (6 + gripper)."""
    task_dir = tmp_path / ENV_ID
    shutil.copytree(dataset / ENV_ID, task_dir)
    saved = replay_tool(task_dir / "trajectory.h5", "-c", "pd_ee_delta_pose", "--use-first-env-state", "--save-traj")
    assert saved >= 1
    with h5py.File(task_dir / "trajectory.state.pd_ee_delta_pose.physx_cpu.h5", "r") as f:
        assert len(f) == saved
        for traj in f.values():
            assert traj["actions"].shape[1] == 7 and bool(traj["success"][-1])


def test_dataset_info_fixes_a_recorded_render_backend(dataset, tmp_path, capsys):
    """Datasets collected before render_backend was left out: dataset-info names the file and the
    fix in one line; --fix removes the key (atomically) and changes nothing else."""
    shutil.copytree(dataset, tmp_path / "old")
    meta_path = tmp_path / "old" / ENV_ID / "trajectory.json"
    meta = json.loads(meta_path.read_text())
    assert "render_backend" not in meta["env_info"]["env_kwargs"]
    meta["env_info"]["env_kwargs"]["render_backend"] = "none"
    meta_path.write_text(json.dumps(meta))
    assert main(["dataset-info", str(tmp_path / "old")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(meta_path) in err and "render_backend='none'" in err and "--fix" in err
    assert main(["dataset-info", str(tmp_path / "old"), "--fix"]) == 0
    assert f"fixed: {meta_path}" in capsys.readouterr().out
    assert json.loads(meta_path.read_text()) == json.loads((dataset / ENV_ID / "trajectory.json").read_text())
    assert main(["dataset-info", str(tmp_path / "old"), "--fix"]) == 0
    assert "fixed" not in capsys.readouterr().out


def test_dataset_info_adds_the_timed_labels_to_an_older_dataset(dataset, tmp_path, capsys):
    """A dataset collected before the timed labels: --fix adds them, to trajectory.h5 and the
    shards, from the recorded actions and states, equal to what collection writes."""
    shutil.copytree(dataset, tmp_path / "old")
    task_dir = tmp_path / "old" / ENV_ID
    files = [task_dir / "trajectory.h5", *sorted((task_dir / "shards").glob("seed_*.h5"))]
    for path in files:
        with h5py.File(path, "a") as f:
            for name in f:
                del f[name]["timed"]
    with pytest.raises(ValueError, match=r"has no timed labels; `physmani-ms dataset-info --fix"):
        DemoDataset(tmp_path / "old", "train")
    assert main(["dataset-info", str(tmp_path / "old"), "--fix"]) == 0
    out = capsys.readouterr().out
    assert all(f"fixed: {path} (timed labels" in out for path in files)
    for path in files:
        fixed, collected = _h5_tree(path), _h5_tree(dataset / path.relative_to(tmp_path / "old"))
        for name in (n for n in collected if n.split("/")[1:2] == ["timed"]):
            np.testing.assert_array_equal(fixed[name], collected[name], err_msg=name)


def _sim_tcp(robot, tcp_link, arm_qpos):
    """SAPIEN's own forward kinematics: the TCP link's pose [7] with the arm at ``arm_qpos``."""
    qpos = robot.get_qpos().clone()
    qpos[0, :7] = qpos.new_tensor(np.asarray(arm_qpos, dtype=np.float32))
    robot.set_qpos(qpos)
    return tcp_link.pose.raw_pose[0].numpy()


def test_chunk_labels_are_the_commanded_targets_of_the_next_steps(dataset):
    """At each sample's step t: the J = 16 waypoints equal the simulator's forward kinematics
    of the recorded actions t + 1 ... t + 16 (the last repeating past the end), the gripper
    commands their sign, and the proprioception the simulator's TCP at the recorded joint
    positions of steps t - 20, t - 10, t (clamped at 0) with the recorded finger opening."""
    task_dir = dataset / ENV_ID
    samples = DemoDataset(dataset, "train", action="chunk", horizon=16, query_every=10)
    env = make_task_env(ENV_ID)
    env.reset(seed=0)
    robot = env.unwrapped.agent.robot
    tcp_link = env.unwrapped.agent.tcp
    try:
        with h5py.File(task_dir / "trajectory.h5", "r") as f:
            assert len(samples) > 0
            for index in range(len(samples)):
                _, name, t = samples.samples[index]
                sample = samples[index]
                actions = f[name]["actions"][:]
                qpos = f[name]["env_states/articulations/panda"][:, 13:22]
                assert sample["step"] == t < len(actions)
                for k, waypoint in enumerate(sample["waypoints"]):
                    row = min(t + k, len(actions) - 1)
                    reference = _sim_tcp(robot, tcp_link, actions[row, :7])
                    np.testing.assert_allclose(waypoint[:3], reference[:3], atol=2e-5)
                    assert abs(abs(float(np.dot(waypoint[3:7], reference[3:]))) - 1) < 1e-5
                    assert waypoint[7] == float(actions[row, 7] > 0)
                for k, s in enumerate([max(0, t - 20), max(0, t - 10), t]):
                    reference = _sim_tcp(robot, tcp_link, qpos[s, :7])
                    np.testing.assert_allclose(sample["proprio_history"][k, :3], reference[:3], atol=2e-5)
                    assert sample["proprio_history"][k, 7] == pytest.approx(qpos[s, 7] + qpos[s, 8], abs=1e-6)
    finally:
        env.close()


def test_every_k_renders_every_kth_step(dataset, tmp_path):
    """--observations every:20 renders steps 0, 20, 40, ... of each episode, and those frames
    are the ones the keypose frames share (the same replay)."""
    from physmani_ms.data.observations import replay_observations

    task_dir = tmp_path / ENV_ID
    shutil.copytree(dataset / ENV_ID, task_dir)
    replay_observations(task_dir, "every:20", progress=False)
    with h5py.File(task_dir / "trajectory.h5", "r") as trajs, h5py.File(task_dir / "observations.h5", "r") as obs, \
            h5py.File(dataset / ENV_ID / "observations.h5", "r") as keyframes:
        assert obs.attrs["frames"] == "every:20"
        for name in trajs:
            steps = obs[name]["step"][:]
            np.testing.assert_array_equal(steps, np.arange(0, len(trajs[name]["actions"]) + 1, 20))
            np.testing.assert_array_equal(obs[name]["rgb"][0], keyframes[name]["rgb"][0])  # step 0 in both


def test_interrupted_collection_resumes_to_the_same_files(dataset, tmp_path, monkeypatch):
    real = collect_module.record_episode
    calls = []

    def interrupted(*args):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(args[1])
        return real(*args)

    monkeypatch.setattr(collect_module, "record_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect(ENV_ID, NUM, tmp_path, observations=None, progress=False)
    # A process killed mid-episode leaves an uncommitted shard (no .json) behind.
    shards = tmp_path / ENV_ID / "shards"
    (shards / f"seed_{calls[-1] + 1:06d}.h5").write_bytes(b"half-written")
    monkeypatch.setattr(collect_module, "record_episode", real)
    collect(ENV_ID, NUM, tmp_path, observations=None, progress=False)

    ours, reference = tmp_path / ENV_ID, dataset / ENV_ID
    a, b = _h5_tree(ours / "trajectory.h5"), _h5_tree(reference / "trajectory.h5")
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    for name in ("trajectory.json", "split.json"):
        assert json.loads((ours / name).read_text()) == json.loads((reference / name).read_text())
    attempts = json.loads((ours / "attempts.json").read_text())
    assert sorted(map(int, attempts)) == list(range(len(attempts)))  # consecutive, no duplicates


def test_start_noise_spreads_the_arm_start_and_keeps_the_scene(tmp_path, capsys):
    """--start-noise 0.3: the recorded episode starts at the arm pose of a fresh env made with
    robot_init_qpos_noise=0.3 and reset with the seed (a replay), far from a default reset's,
    with the same cube; the demo replays to success from there; and the folder is not resumed
    with another noise."""
    task_dir = collect(ENV_ID, 1, tmp_path, observations=None, progress=False, start_noise=0.3)
    meta = json.loads((task_dir / "trajectory.json").read_text())
    assert meta["env_info"]["env_kwargs"]["robot_init_qpos_noise"] == 0.3
    seed = meta["episodes"][0]["episode_seed"]
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        start = index_dict(f["traj_0/env_states"], 0)
        actions = f["traj_0/actions"][:]
    starts = {}
    for noise in (0.3, None):
        env = make_task_env(ENV_ID, **({} if noise is None else dict(robot_init_qpos_noise=noise)))
        env.reset(seed=seed)
        state = env.unwrapped.get_state_dict()
        starts[noise] = (state["articulations"]["panda"][0].numpy(), state["actors"]["cube"][0].numpy())
        if noise is not None:
            for action in actions:
                *_, info = env.step(action)
            assert bool(info["success"][0])
        env.close()
    np.testing.assert_allclose(starts[0.3][0], start["articulations"]["panda"], atol=1e-6)
    np.testing.assert_allclose(starts[0.3][1], starts[None][1], atol=1e-6)  # the scene is drawn as without it
    arm = slice(13, 20)  # an articulation's state: root pose (7), root velocity (6), qpos (9), qvel (9)
    assert np.abs(starts[0.3][0][arm] - starts[None][0][arm]).max() > 0.1
    assert main(["collect", "--out", str(tmp_path), "--num-success", "2", "--observations", "none"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "was collected with start noise 0.3 rad, not 0.02" in err


def test_replayed_observations_equal_live_ones(dataset):
    """Step the recorded actions in a rendering env and compare its live observation at the
    first keypose with the frame rendered by replaying the env state."""
    task_dir = dataset / ENV_ID
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        actions = f["traj_0/actions"][:]
        step = int(f["traj_0/keyposes/step"][0])
    with h5py.File(task_dir / "observations.h5", "r") as f:
        group = f["traj_0"]
        index = list(group["step"][:]).index(step)
        replayed = {k: group[k][index] for k in group if k != "step"}
        seed = int(group.attrs["seed"])
    env = make_render_env(ENV_ID)
    obs, _ = env.reset(seed=seed)
    for action in actions[:step]:
        obs, *_ = env.step(action)
    live = frame_from_obs(env.unwrapped, obs)
    env.close()
    for key in ("intrinsic_cv", "extrinsic_cv", "qpos", "tcp_pose", "target_pose"):
        np.testing.assert_allclose(live[key], replayed[key], atol=1e-3, err_msg=key)
    assert np.abs(live["rgb"].astype(int) - replayed["rgb"]).mean() < 1.0
    assert np.mean(live["segmentation"] == replayed["segmentation"]) > 0.995
    assert np.median(np.abs(live["depth"].astype(int) - replayed["depth"])) <= 1


def test_reader_samples_agree_with_the_keyposes(dataset):
    task_dir = dataset / ENV_ID
    split = json.loads((task_dir / "split.json").read_text())
    samples = DemoDataset(dataset, "train", history=2, horizon=2)
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        counts = {i: len(f[f"traj_{i}/keyposes/step"]) for i in split["train"]["episode_ids"]}
        poses = {i: f[f"traj_{i}/keyposes/tcp_pose"][:] for i in counts}
        steps = {i: f[f"traj_{i}/keyposes/step"][:] for i in counts}
    assert len(samples) == sum(counts.values())  # the reset frame and every keypose's but the last
    first = samples[0]
    assert first["step"] == 0 and first["rgb"].shape == (4, 128, 128, 3)
    assert first["seed"] in split["train"]["seeds"]
    episode = split["train"]["episode_ids"][0]
    second = samples[1]
    # The frame of sample 1 is where keypose 0 was reached: the observed TCP is that keypose.
    np.testing.assert_allclose(second["proprio_history"][-1, :3], poses[episode][0][:3], atol=1e-4)
    np.testing.assert_allclose(second["next_keyposes"][:, :7], poses[episode][1:3], atol=1e-6)
    np.testing.assert_array_equal(second["keypose_offsets"], steps[episode][1:3] - steps[episode][0])
    assert (second["segmentation"] == second["target_id"]).any()  # the target is in view


def test_split_is_100_20_40_and_depends_only_on_the_seeds():
    seeds = list(range(7, 167))
    split = split_seeds(seeds)
    assert [len(split[k]) for k in ("train", "val", "test")] == [100, 20, 40]
    assert sorted(split["train"] + split["val"] + split["test"]) == seeds
    assert split_seeds(seeds[::-1]) == split
    assert split_seeds(list(range(160))) != split_seeds(list(range(1, 161)))


def test_dataset_info_counts_and_validates(dataset, capsys):
    assert main(["dataset-info", str(dataset)]) == 0
    out = capsys.readouterr().out
    summary = validate_task(dataset / ENV_ID)
    assert f"| {ENV_ID} | {NUM} | {summary.splits['train']} |" in out
    assert summary.observation_frames == summary.keyposes + NUM  # + the reset frame of each


@pytest.mark.parametrize("name", ["trajectory.h5", "trajectory.json", "observations.h5"])
def test_a_truncated_file_is_named_in_one_line(dataset, tmp_path, capsys, name):
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    path = copy / ENV_ID / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    assert main(["dataset-info", str(copy)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(path) in err


def test_dataset_folder_errors():
    with pytest.raises(ValueError, match="does not exist"):
        task_dirs("/nonexistent/demos")
    with pytest.raises(ValueError, match="invalid observations 'every'"):
        collect(ENV_ID, 1, "/tmp/unused", observations="every")
