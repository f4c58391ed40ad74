"""Pictures and videos of the registered tasks: the PNG contact sheet and one MP4 per task.

The robot holds its rest pose (zero ``pd_joint_delta_pos`` actions) while each task's fixture
moves, so the pictures show the motion the robot has to anticipate. Frames come from the human
render camera. Every output is written atomically (temporary file, then rename).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from mani_skill.utils.wrappers.record import RecordEpisode
from PIL import Image, ImageDraw
from tqdm import tqdm

from physmani_ms.atomic_io import atomic_path
from physmani_ms.tasks import ALL_ENV_IDS, check_env_ids


@dataclass
class ShowcaseResult:
    contact_sheet: Path
    frames: dict[str, Path]
    videos: dict[str, Path]


def _hold_action(env) -> torch.Tensor:
    return torch.zeros(env.action_space.shape)


def _frame(env) -> np.ndarray:
    return env.render()[0].cpu().numpy()


def _save_png(image: Image.Image, path: Path) -> None:
    with atomic_path(path) as tmp:
        image.save(tmp, format="PNG")


def _labelled(frame: np.ndarray, label: str) -> Image.Image:
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 0, image.width, 14], fill=(0, 0, 0))
    draw.text((4, 2), label, fill=(255, 255, 255))
    return image


def record_task(env_id: str, video_path: Path, seed: int = 0, seconds: float = 2.0,
                size: int = 256, snapshot_seconds: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Write an MP4 of ``seconds`` of the task with ManiSkill's ``RecordEpisode``; return the
    reset frame and the frame after ``snapshot_seconds``, [size, size, 3] uint8 each."""
    video_path.parent.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id, obs_mode="state", render_mode="rgb_array",
                   human_render_camera_configs=dict(width=size, height=size))
    steps_per_second = round(1 / env.unwrapped.control_timestep)
    snapshot_step = round(snapshot_seconds * steps_per_second)
    total_steps = max(round(seconds * steps_per_second), snapshot_step)
    with tempfile.TemporaryDirectory(dir=video_path.parent) as tmp:
        env = RecordEpisode(env, output_dir=tmp, save_trajectory=False, save_video=True,
                            save_on_reset=False, video_fps=steps_per_second)
        try:
            env.reset(seed=seed)
            first = _frame(env)
            for step in range(1, total_steps + 1):
                env.step(_hold_action(env))
                if step == snapshot_step:
                    later = _frame(env)
            env.flush_video(name="video")
        finally:
            env.close()
        os.replace(Path(tmp) / "video.mp4", video_path)
    return first, later


def run_showcase(out_dir: Path, env_ids: tuple[str, ...] = (), seed: int = 0,
                 video_seconds: float = 2.0, size: int = 256) -> ShowcaseResult:
    """Contact sheet plus per-task PNG pairs (reset | +1 s) and MP4s, under ``out_dir``.

    The sheet puts two tasks per row (with the default ids: each normal variant beside its High
    variant)."""
    env_ids = tuple(env_ids) or tuple(ALL_ENV_IDS)
    check_env_ids(env_ids)
    out_dir = Path(out_dir)
    rows, frames, videos = [], {}, {}
    for env_id in tqdm(env_ids, desc="physmani-ms demo", unit="task"):
        videos[env_id] = out_dir / "videos" / f"{env_id}.mp4"
        first, later = record_task(env_id, videos[env_id], seed=seed, seconds=video_seconds, size=size)
        pair = np.concatenate([np.asarray(_labelled(first, f"{env_id}  t=0 s")),
                               np.asarray(_labelled(later, "t=1 s"))], axis=1)
        frames[env_id] = out_dir / "frames" / f"{env_id}.png"
        _save_png(Image.fromarray(pair), frames[env_id])
        rows.append(pair)
    if len(rows) % 2:
        rows.append(np.zeros_like(rows[0]))
    grid = np.concatenate([np.concatenate(rows[i:i + 2], axis=1) for i in range(0, len(rows), 2)], axis=0)
    sheet = out_dir / "contact_sheet.png"
    _save_png(Image.fromarray(grid), sheet)
    return ShowcaseResult(contact_sheet=sheet, frames=frames, videos=videos)
