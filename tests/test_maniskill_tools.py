"""ManiSkill's own trajectory tools work on PhysMani envs: RecordEpisode writes .h5 + .json
whose env states (including the motion law and its clock) replay_trajectory replays."""

import json
import subprocess
import sys

import gymnasium as gym
import torch
from mani_skill.utils.wrappers.record import RecordEpisode

from conftest import hold_action, place


def test_recorded_episode_replays_with_env_states(tmp_path):
    env = gym.make("PhysManiDropHoop-v1", obs_mode="state", render_backend="none")
    env = RecordEpisode(env, output_dir=str(tmp_path), save_video=False, trajectory_name="traj")
    env.reset(seed=3)
    u = env.unwrapped
    for _ in range(5):
        env.step(hold_action(env))
    place(u.ball, u.hoop.pose.p + torch.tensor([0.0, 0.0, u.hoop_height - u.basket_depth + 0.03]))
    for _ in range(10):
        *_, info = env.step(hold_action(env))
    assert info["success"].all()
    env.close()

    meta = json.loads((tmp_path / "traj.json").read_text())
    assert meta["env_info"]["env_id"] == "PhysManiDropHoop-v1" and len(meta["episodes"]) == 1
    out = subprocess.run(
        [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(tmp_path / "traj.h5"),
         "--use-env-states", "-b", "physx_cpu", "--save-traj", "-o", "state"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "1/1=100.00% demos saved" in out.stdout + out.stderr  # the replay reached success too
