"""DAgger data: the policy's steps, then the expert's from where it left the arm; the episode
replays to success in a fresh env, its keyposes sit at their steps from the reset, and only the
expert's steps are samples."""

import json

import h5py
import numpy as np
import pytest
import torch

from physmani_ms.actions import TimedAction
from physmani_ms.cli import main
from physmani_ms.data.collect import record_episode
from physmani_ms.data.dagger import collect_dagger, handover_step, policy_prefix
from physmani_ms.data.dataset import DemoDataset
from physmani_ms.eval.policies import TimedPolicy
from physmani_ms.policy.checkpoint import save_checkpoint
from physmani_ms.policy.config import policy_config
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.tasks.envs import make_task_env

ENV_ID = "PhysManiPickCube-v1"


class HoldPolicy(TimedPolicy):
    """Holds the TCP where it is at each query, gripper open."""

    def query(self, task, obs, env_ids, step, proprio):
        return [TimedAction.chunk(np.tile(proprio[i, -1, :7], (self.horizon, 1)), [True] * self.horizon)
                for i in range(len(env_ids))]


def test_the_expert_takes_over_where_the_policy_leaves_the_arm(tmp_path):
    """With a policy that holds the arm, the recorded actions before the handover step hold the
    reset joints with the gripper open; from there on the expert's actions solve the task."""
    seed, low, high = 1, 6, 9
    h = handover_step(seed, low, high)
    record = record_episode(ENV_ID, seed, tmp_path, prefix=policy_prefix(HoldPolicy(), 10, ENV_ID, None, low, high))
    assert record["success"], record
    env = make_task_env(ENV_ID)
    env.reset(seed=seed)
    start = env.unwrapped.agent.robot.get_qpos()[0, :7].numpy()
    env.close()
    with h5py.File(tmp_path / "shards" / f"seed_{seed:06d}.h5", "r") as f:
        traj = f["traj_0"]
        actions = traj["actions"][:]
        assert traj.attrs["handover_step"] == h and low <= h <= high
        assert traj["keyposes/step"][0] > h
    np.testing.assert_allclose(actions[:h, :7], np.tile(start, (h, 1)), atol=2e-3)
    assert np.all(actions[:h, 7] == 1.0)
    assert np.abs(actions[h:, :7] - start).max() > 0.1  # the expert moves the arm


@pytest.fixture(scope="module")
def dagger(pickcube_demos, tmp_path_factory):
    """Two DAgger episodes of an untrained checkpoint over the demos' train seeds."""
    root = tmp_path_factory.mktemp("dagger")
    config = policy_config("small")
    torch.manual_seed(0)
    save_checkpoint(root / "policy.pt", dict(config=config.to_dict(), model=ActionPolicy(config).state_dict(),
                                             tasks=[ENV_ID]))
    task_dir = collect_dagger(ENV_ID, root / "policy.pt", pickcube_demos, root / "out", handover="4-6",
                              observations="every:10", progress=False)
    return pickcube_demos, root, task_dir


def test_a_dagger_episode_replays_to_success_with_its_keyposes_at_their_steps(dagger):
    """Replayed from the reset in a fresh env (the simulator as the reference), each kept
    episode succeeds, and the TCP is at each keypose's pose at its step."""
    _, _, task_dir = dagger
    meta = json.loads((task_dir / "trajectory.json").read_text())
    assert meta["episodes"]
    split = json.loads((task_dir / "split.json").read_text())
    assert split["train"]["seeds"] == sorted(ep["episode_seed"] for ep in meta["episodes"])
    assert split["val"]["seeds"] == split["test"]["seeds"] == []
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        for ep in meta["episodes"]:
            traj = f[f"traj_{ep['episode_id']}"]
            h = int(traj.attrs["handover_step"])
            assert h == ep["handover_step"] == handover_step(ep["episode_seed"], 4, 6)
            steps, poses = traj["keyposes/step"][:], traj["keyposes/tcp_pose"][:]
            assert steps[0] > h
            env = make_task_env(ENV_ID)
            env.reset(seed=ep["episode_seed"])
            tcp = [env.unwrapped.agent.tcp_pose.raw_pose[0].numpy()]
            for action in traj["actions"][:]:
                *_, info = env.step(action)
                tcp.append(env.unwrapped.agent.tcp_pose.raw_pose[0].numpy())
            env.close()
            assert bool(info["success"][0])
            np.testing.assert_allclose(np.array(tcp)[steps, :3], poses[:, :3], atol=1e-3)


def test_only_the_experts_steps_are_samples_and_they_join_the_demos(dagger):
    demos, _, task_dir = dagger
    samples = DemoDataset(task_dir.parent, "train", action="chunk", horizon=16).samples
    with h5py.File(task_dir / "trajectory.h5", "r") as f, h5py.File(task_dir / "observations.h5", "r") as obs:
        expected = [(task_dir, name, int(t)) for name in sorted(f, key=lambda n: int(n.removeprefix("traj_")))
                    for t in obs[f"{name}/step"][:] if f[name].attrs["handover_step"] <= t < len(f[name]["actions"])]
        assert any(t < f[name].attrs["handover_step"] for name in f for t in obs[f"{name}/step"][:])  # rendered, not sampled
    assert samples == expected and samples
    demo_samples = DemoDataset(demos, "train", action="chunk", horizon=16).samples
    both = DemoDataset([demos, task_dir.parent], "train", action="chunk", horizon=16).samples
    assert both == demo_samples + expected
    assert len(DemoDataset(task_dir.parent, "val", action="chunk", horizon=16)) == 0


def test_a_dagger_folder_resumes_only_with_its_own_settings(dagger, capsys):
    demos, root, task_dir = dagger
    before = (task_dir / "trajectory.h5").read_bytes()
    collect_dagger(ENV_ID, root / "policy.pt", demos, root / "out", handover="4-6", observations="every:10",
                   progress=False)  # nothing left to do
    assert (task_dir / "trajectory.h5").read_bytes() == before
    code = main(["collect-dagger", "--policy", str(root / "policy.pt"), "--data", str(demos), "--out",
                 str(root / "out"), "--handover", "5-8"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "another handover" in err
    code = main(["collect-dagger", "--policy", str(root / "policy.pt"), "--data", str(demos), "--out",
                 str(root / "other"), "--handover", "9-3"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "invalid handover '9-3'" in err and not (root / "other").exists()
