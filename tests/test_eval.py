"""The closed-loop evaluation harness: the expert policy scores as ``physmani-ms expert`` does;
timed keyposes are reached in the simulator at their steps, latency holds the arm for exactly
ceil(L / 50 ms) steps, planning failures hold and are counted; 1 and 2 workers, shards + merge and a run killed with
SIGKILL and resumed all give the same per-episode results as one uninterrupted run."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from physmani_ms.cli import main
from physmani_ms.actions import TimedAction
from physmani_ms.eval.closed_loop import run_closed_loop
from physmani_ms.eval.harness import evaluate, jobs
from physmani_ms.eval.settings import EvalSettings
from physmani_ms.eval.latency import Latency
from physmani_ms.eval.policies import TimedPolicy
from physmani_ms.experts.runner import evaluate_expert

ENV_ID = "PhysManiPickCube-v1"
TIMING = ("wall_s", "planning_s", "measured_latency_ms", "executor_ms_per_step")


def _results(summary: dict) -> list[dict]:
    """The per-episode records without their timings (which differ from run to run)."""
    return [{k: v for k, v in e.items() if k not in TIMING} for e in summary["episodes"]]


class ActionLog(gym.Wrapper):
    """Keeps every action stepped (the reference for what the loop commanded) and the arm's
    joint positions at reset."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self.reset_qpos = self.env.unwrapped.agent.robot.get_qpos()[0, :7].numpy().astype(np.float64)
        return out

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
        return super().step(action)


class FixedKeyposes(TimedPolicy):
    """Keyposes ``(pose, gripper_open, due step)`` in order: at each query, the first one not
    yet due; none once all are past (the arm holds)."""

    def __init__(self, keyposes):
        super().__init__("keypose", 16)
        self.keyposes = keyposes

    def reset(self, seeds, env_id):
        self.tcp_at_query = {}

    def query(self, task, obs, env_ids, step, proprio):
        self.tcp_at_query[step] = task.agent.tcp_pose.raw_pose[0].cpu().numpy()
        ahead = next(((p, o, due) for p, o, due in self.keyposes if due > step), None)
        return [TimedAction() if ahead is None else TimedAction.keypose(ahead[0], ahead[1], ahead[2] - step)]


def _pose(p):
    """A TCP pose at ``p`` pointing straight down (wxyz (0, 1, 0, 0): the tasks' rest orientation)."""
    return np.array([*p, 0.0, 1.0, 0.0, 0.0])


def _env(**kwargs):
    return ActionLog(gym.make(ENV_ID, obs_mode="state", control_mode="pd_joint_pos", render_backend="none", **kwargs))


def test_expert_policy_scores_as_physmani_ms_expert(tmp_path):
    summary = evaluate(EvalSettings((ENV_ID,), "0-2", "expert"), tmp_path / "eval.json", progress=False)
    reference = evaluate_expert(ENV_ID, [0, 1, 2], progress=False)
    assert [(e["seed"], e["success"], e["steps"]) for e in summary["episodes"]] == \
        [(e["seed"], e["success"], e["steps"]) for e in reference["episodes"]]
    assert summary["success_rate"][ENV_ID] == reference["success_rate"]


@pytest.mark.parametrize("latency_ms", [0, 250])
def test_keyposes_are_reached_after_the_charged_latency(latency_ms):
    """Two timed keyposes, a due at step 25 and b (closing) at step 45 (the untimed paths take
    18 and 9 steps): the arm's command does
    not change for ceil(L / 50 ms) steps after the first query; the loop queries every 10 steps
    and at each arrival; the sim's own TCP is within 1 cm of a at its arrival and of b at the
    end, and the closing keypose closes the fingers from the step after its arrival."""
    a, b = _pose([0.0, 0.1, 0.2]), _pose([0.05, -0.05, 0.12])
    policy = FixedKeyposes([(a, True, 25), (b, False, 45)])
    env = _env()
    try:
        record = run_closed_loop(env, policy, ENV_ID, [0], 10, Latency.parse(str(latency_ms)))[0]
        delay = math.ceil(latency_ms / 50)
        assert record["charged_latency_steps"][0] == delay
        actions = np.stack(env.actions)
        np.testing.assert_allclose(actions[:delay, :7], np.tile(env.reset_qpos, (delay, 1)), atol=1e-6)
        assert np.abs(actions[delay + 1, :7] - env.reset_qpos).max() > 1e-4  # moving once it arrives
        assert record["decision_steps"][:7] == [0, 10, 20, 25, 30, 40, 45]
        np.testing.assert_allclose(policy.tcp_at_query[25][:3], a[:3], atol=0.01)
        np.testing.assert_allclose(policy.tcp_at_query[45][:3], b[:3], atol=0.01)
        tcp = env.unwrapped.agent.tcp_pose.raw_pose[0].numpy()
        np.testing.assert_allclose(tcp[:3], b[:3], atol=0.01)
        assert abs(abs(float(np.dot(tcp[3:], b[3:]))) - 1) < 1e-3
        assert (actions[:45, 7] == 1).all() and (actions[45:, 7] == -1).all()
        assert env.unwrapped.agent.robot.get_qpos()[0, 7:].sum() < 0.03  # fingers closed (on nothing)
        assert record["planning_failures"] == record["late_arrivals"] == 0 and record["steps"] == len(actions)
    finally:
        env.close()


def test_the_reach_to_the_cube_matches_a_replay_of_the_commanded_actions():
    """The record's reach (the TCP to the cube's centre as each action is sent: at the first
    closing action, and its least value up to then) against a fresh env of the same seed
    stepped with the logged actions, measured there before each step."""
    policy = FixedKeyposes([(_pose([0.0, 0.1, 0.2]), True, 25), (_pose([0.05, -0.05, 0.12]), False, 45)])
    env = _env()
    try:
        record = run_closed_loop(env, policy, ENV_ID, [0], 10, Latency.parse("0"))[0]
        actions = np.stack(env.actions)
    finally:
        env.close()
    first_close = int(np.flatnonzero(actions[:, 7] == -1)[0])
    replay = _env()
    try:
        replay.reset(seed=0)
        distances = []
        for action in actions[:first_close + 1]:
            task = replay.unwrapped
            distances.append(float(np.linalg.norm(task.agent.tcp_pose.p[0].numpy() - task.cube.pose.p[0].numpy())))
            replay.step(action)
    finally:
        replay.close()
    assert min(distances) < distances[0] - 0.05  # the arm came closer on its way
    assert record["grasp_miss_mm"] == pytest.approx(1000 * distances[-1], abs=0.06)
    assert record["closest_mm"] == pytest.approx(1000 * min(distances), abs=0.06)


def test_a_planning_failure_holds_the_arm_and_is_counted():
    far = _pose([1.5, 0.0, 0.2])  # 2 m from the robot's base: out of reach
    env = _env(max_episode_steps=45)  # 5 queries, each a failed screw and RRT-Connect plan
    try:
        record = run_closed_loop(env, FixedKeyposes([(far, True, 10_000)]), ENV_ID, [0], 10, Latency.parse("0"))[0]
        actions = np.stack(env.actions)
        assert np.abs(actions[:, :7] - actions[0, :7]).max() == 0  # held still throughout
        queries = len(record["decision_steps"])
        assert record["planning_failures"] == queries == math.ceil(record["steps"] / 10)
        assert not record["success"] and record["failure"] == "planning failure"
    finally:
        env.close()


def test_latency_in_steps():
    dt = 0.05
    assert [Latency.parse(str(ms)).steps(1.0, dt) for ms in (0, 50, 100, 250, 260, 300)] == [0, 1, 2, 5, 6, 6]
    assert Latency.parse("measured").steps(0.051, dt) == 2 and Latency.parse("measured").steps(0.0, dt) == 0


def test_one_and_two_workers_give_the_same_episodes(tmp_path):
    env_ids = (ENV_ID, "PhysManiPlaceCupHigh-v1")
    one = evaluate(EvalSettings(env_ids, "0-1", "expert-keyposes", "keypose"), tmp_path / "one.json", progress=False)
    two = evaluate(EvalSettings(env_ids, "0-1", "expert-keyposes", "keypose", workers=2), tmp_path / "two.json",
                   progress=False)
    assert _results(one) == _results(two)
    assert {e["success"] for e in one["episodes"]} == {True, False}  # these seeds show both outcomes


def test_shards_partition_the_jobs_and_merge_into_the_whole(tmp_path):
    settings = EvalSettings((ENV_ID, "PhysManiPushButton-v1"), "0-4", "random")
    every = jobs(settings)
    shards = [jobs(EvalSettings(settings.env_ids, settings.seeds, "random", shard=f"{i}/3")) for i in range(3)]
    assert sorted(j for shard in shards for j in shard) == sorted(every) and len(every) == 10
    small = EvalSettings((ENV_ID,), "0-2", "random")
    whole = evaluate(small, tmp_path / "whole.json", progress=False)
    parts = [tmp_path / f"part{i}.json" for i in range(2)]
    for i, path in enumerate(parts):
        evaluate(EvalSettings(small.env_ids, small.seeds, "random", shard=f"{i}/2"), path, progress=False)
    assert main(["eval-merge", *map(str, parts), "--json", str(tmp_path / "merged.json")]) == 0
    merged = json.loads((tmp_path / "merged.json").read_text())
    assert _results(merged) == _results(whole) and merged["success_rate"] == whole["success_rate"]
    assert (tmp_path / "merged.md").read_text().count(ENV_ID) == 1


def test_a_killed_run_resumes_without_losing_or_repeating_episodes(tmp_path):
    out = tmp_path / "killed.json"
    episodes = tmp_path / "killed_episodes" / ENV_ID
    command = [str(Path(sys.executable).parent / "physmani-ms"), "eval", "--policy", "random", "--seeds", "0-3",
               "--json", str(out)]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while len(list(episodes.glob("seed_*.json"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        os.killpg(run.pid, signal.SIGKILL)
        run.wait()
    before = {p.name: p.read_text() for p in episodes.glob("seed_*.json")}
    assert 2 <= len(before) < 4 and not out.exists()
    resumed = evaluate(EvalSettings((ENV_ID,), "0-3", "random"), out, progress=False)
    assert sorted(p.name for p in episodes.glob("seed_*.json")) == [f"seed_{s:06d}.json" for s in range(4)]
    assert all((episodes / name).read_text() == text for name, text in before.items())  # not rerun
    whole = evaluate(EvalSettings((ENV_ID,), "0-3", "random"), tmp_path / "whole.json", progress=False)
    assert _results(resumed) == _results(whole)


def test_resuming_with_other_settings_is_refused(tmp_path):
    evaluate(EvalSettings((ENV_ID,), "0", "random"), tmp_path / "a.json", progress=False)
    with pytest.raises(ValueError, match="latency='0', not '250'") as err:
        evaluate(EvalSettings((ENV_ID,), "0", "random", latency="250"), tmp_path / "a.json", progress=False)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("argv, needle", [
    (["--policy", "ckpt.zip"], "unknown policy 'ckpt.zip'; allowed: expert"),
    (["--policy", "missing.pt"], "checkpoint 'missing.pt' does not exist"),
    (["--env-ids", "PhysManiPickBall-v1"], "unknown env id 'PhysManiPickBall-v1'"),
    (["--shard", "2/2"], "invalid shard '2/2'"),
    (["--latency", "soon"], "invalid latency 'soon'"),
    (["--num-envs", "8", "--policy", "random"], "num_envs=8 needs the GPU sim"),
    (["--latency", "250", "--horizon", "12"], "invalid horizon 12 for query_every 10 and a latency of 5 steps"),
    (["--policy", "expert-keyposes"], "policy 'expert-keyposes' answers in keyposes, not action 'chunk'"),
    (["--action", "dense"], "invalid action 'dense'; allowed: chunk, keypose"),
])
def test_bad_eval_input_is_one_line(argv, needle, tmp_path, capsys):
    if "--num-envs" in argv and torch.cuda.is_available():
        pytest.skip("CUDA is available here, so num_envs > 1 is allowed")
    assert main(["eval", *argv, "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err


def test_best_three_of_the_last_five_checkpoints(tmp_path, capsys):
    """Six checkpoints' summaries: the first is out (not among the last 5), and of the rest the
    three best by mean success give mean and std per task, computed here by hand."""
    rates = [(1.0, 1.0), (0.2, 0.4), (0.6, 0.8), (0.0, 0.2), (0.9, 0.5), (0.4, 0.4)]
    paths = []
    for i, (a, b) in enumerate(rates):
        path = tmp_path / f"ckpt{i}.json"
        path.write_text(json.dumps(dict(success_rate={"A-v1": a, "B-v1": b}, mean_success_rate=(a + b) / 2)))
        paths.append(str(path))
    assert main(["eval-checkpoints", *paths, "--json", str(tmp_path / "best.json")]) == 0
    result = json.loads((tmp_path / "best.json").read_text())
    chosen = [rates[2], rates[4], rates[5]]  # means 0.7, 0.7, 0.4 beat 0.3 and 0.1; ckpt0 is too old
    assert result["chosen"] == [paths[2], paths[4], paths[5]]
    for task, column in (("A-v1", 0), ("B-v1", 1)):
        values = [r[column] for r in chosen]
        mean = sum(values) / 3
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / 3)
        assert result["success_rate"][task] == pytest.approx([mean, std])
    assert "+-" in (tmp_path / "best.md").read_text()


class PointCloudProbe(FixedKeyposes):
    """A point-cloud policy that records, at each query, what it saw against the stepping env."""

    obs_mode = "pointcloud"

    def query(self, task, obs, env_ids, step, proprio):
        cloud = obs["pointcloud"]
        target = int(task.moving_target.per_scene_id[0])
        on_target = (cloud["segmentation"][0, :, 0] == target) & (cloud["xyzw"][0, :, 3] > 0)
        self.seen.append(dict(obs_tcp=obs["extra"]["tcp_pose"][0].numpy(), tcp=task.agent.tcp_pose.raw_pose[0].numpy(),
                              target_points=cloud["xyzw"][0, on_target, :3].numpy(),
                              target=task.moving_target.pose.p[0].numpy()))
        return super().query(task, obs, env_ids, step, proprio)

    def reset(self, seeds, env_id):
        super().reset(seeds, env_id)
        self.seen = []


def test_a_point_cloud_policy_sees_the_stepping_env_at_each_query():
    """The loop steps in state mode and renders only at queries, through an observer env set
    to the stepping env's state: what the policy sees is where the arm and target are."""
    policy = PointCloudProbe([(_pose([0.0, 0.1, 0.2]), True, 40), (_pose([0.05, 0.0, 0.15]), True, 80)])
    env = _env()
    observer = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        record = run_closed_loop(env, policy, ENV_ID, [0], 10, Latency.parse("0"), observer)[0]
    finally:
        env.close()
        observer.close()
    assert len(policy.seen) == len(record["decision_steps"]) >= 10
    moved = max(np.linalg.norm(seen["target"] - policy.seen[0]["target"]) for seen in policy.seen)
    assert moved > 0.02  # the target moved between queries
    for seen in policy.seen:
        np.testing.assert_allclose(seen["obs_tcp"], seen["tcp"], atol=1e-5)
        assert len(seen["target_points"]) > 20
        assert np.linalg.norm(seen["target_points"].mean(0) - seen["target"]) < 0.03
