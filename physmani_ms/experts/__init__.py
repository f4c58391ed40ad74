"""Privileged scripted experts, one per task group: :func:`expert_for` picks the class for an
env id. See ``base.py`` for the conventions and ``planning.py`` for motion generation."""

from __future__ import annotations

from physmani_ms.experts.base import Expert, ExpertOutcome, Keypose
from physmani_ms.experts.beat_buzz import BeatBuzzExpert
from physmani_ms.experts.drop_into import DepositRubbishExpert, DropHoopExpert
from physmani_ms.experts.insert_peg import InsertPegExpert
from physmani_ms.experts.pick_cube import PickCubeExpert
from physmani_ms.experts.place_cup import PlaceCupExpert
from physmani_ms.experts.push_button import PushButtonExpert
from physmani_ms.experts.remove_cup import RemoveCupExpert
from physmani_ms.tasks.base import ALL_ENV_IDS, check_env_ids

EXPERTS: dict[str, type[Expert]] = {
    name: cls
    for cls in (PickCubeExpert, PushButtonExpert, DropHoopExpert, DepositRubbishExpert, InsertPegExpert,
                PlaceCupExpert, RemoveCupExpert, BeatBuzzExpert)
    for name in cls.env_names
}


def task_name(env_id: str) -> str:
    """``PhysMani{name}[High]-v1`` -> ``name``."""
    return env_id.removeprefix("PhysMani").removesuffix("-v1").removesuffix("High")


def expert_env_ids() -> list[str]:
    """The env ids that have an expert, in registration order."""
    return [env_id for env_id in ALL_ENV_IDS if task_name(env_id) in EXPERTS]


def expert_for(env_id: str) -> type[Expert]:
    """The expert class of ``env_id``; a one-line ``ValueError`` if it is unknown or has none."""
    check_env_ids([env_id])
    cls = EXPERTS.get(task_name(env_id))
    if cls is None:
        raise ValueError(f"no expert for {env_id!r} yet; experts exist for: {', '.join(expert_env_ids())}")
    return cls


__all__ = ["EXPERTS", "Expert", "ExpertOutcome", "Keypose", "expert_env_ids", "expert_for", "task_name"]
