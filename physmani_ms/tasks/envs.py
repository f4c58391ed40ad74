"""Making the tasks' envs for a job, and naming the seeds it runs.

:func:`make_task_env` is the env that the experts act in, demos are collected in and the closed
loop steps: ``state`` observations and ``pd_joint_pos`` control, with no renderer unless a
rendered ``obs_mode`` is asked for (on a machine without CUDA, the CPU one, ``tasks/base.py``).
"""

from __future__ import annotations

import gymnasium as gym


def make_task_env(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id)`` with ``obs_mode="state"``, ``control_mode="pd_joint_pos"`` and no
    renderer unless ``kwargs`` ask otherwise (any ``gym.make`` / ManiSkill keyword)."""
    kwargs.setdefault("obs_mode", "state")
    kwargs.setdefault("render_backend", "none" if kwargs["obs_mode"] in ("state", "state_dict") else "cpu")
    return gym.make(env_id, control_mode="pd_joint_pos", **kwargs)


def parse_seeds(spec: str) -> list[int]:
    """``"0-99"`` (inclusive range), ``"3,5,8"`` or a mix (``"0-4,10"``) -> a list of seeds."""
    seeds: list[int] = []
    try:
        for part in spec.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    except ValueError:
        raise ValueError(f"invalid seeds {spec!r}; allowed: 'A-B' (inclusive), 'A,B,C' or a mix, non-negative ints") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"invalid seeds {spec!r}; allowed: 'A-B' (inclusive), 'A,B,C' or a mix, non-negative ints")
    return seeds
