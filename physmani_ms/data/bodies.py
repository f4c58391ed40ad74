"""The bodies a task's phases act on: the object to grasp until the first close command, then
the moving target it goes to. One table serves the reference predictors, the closed loop's
failure classes and the policy's per-phase probe labels."""

from __future__ import annotations

BODIES = {
    "PickCube": ("cube", "cube"),
    "PushButton": ("button", "button"),
    "DropHoop": ("ball", "hoop"),
    "DepositRubbish": ("rubbish", "bin"),
    "BeatBuzz": ("wand", "wire"),
    "InsertPeg": ("ring", "peg"),
    "PlaceCup": ("cup", "target_branch"),
    "RemoveCup": ("cup", "source_branch"),
}
"""Per task (env id without ``PhysMani``, ``High`` and ``-v1``): the task attributes of the body a
phase acts on, (before the grasp, after it). Where the two differ, the body to grasp is a free
actor, recorded under its attribute's name in ``env_states/actors``."""


def task_name(env_id: str) -> str:
    """``PhysMani{name}[High]-v1`` -> ``name``."""
    return env_id.removeprefix("PhysMani").removesuffix("-v1").removesuffix("High")
