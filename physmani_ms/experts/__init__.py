"""Privileged scripted experts, one per task group: :func:`expert_for` picks the class for an
env id. See ``base.py`` for the conventions and ``planning.py`` for motion generation."""

from __future__ import annotations

from physmani_ms.data.bodies import task_name  # noqa: F401  (re-exported: the experts' task names)
from physmani_ms.experts.base import Expert, ExpertOutcome, Keypose
from physmani_ms.experts.beat_buzz import BeatBuzzExpert
from physmani_ms.experts.drop_into import DepositRubbishExpert, DropHoopExpert
from physmani_ms.experts.insert_peg import InsertPegExpert
from physmani_ms.experts.pick_cube import PickCubeExpert
from physmani_ms.experts.place_cup import PlaceCupExpert
from physmani_ms.experts.push_button import PushButtonExpert
from physmani_ms.experts.remove_cup import RemoveCupExpert
from physmani_ms.tasks.base import check_env_ids

EXPERTS: dict[str, type[Expert]] = {
    name: cls
    for cls in (PickCubeExpert, PushButtonExpert, DropHoopExpert, DepositRubbishExpert, BeatBuzzExpert,
                InsertPegExpert, PlaceCupExpert, RemoveCupExpert)
    for name in cls.env_names
}


def expert_for(env_id: str) -> type[Expert]:
    """The expert class of ``env_id`` (every task has one); a one-line ``ValueError`` naming the
    known ids if ``env_id`` is not one."""
    check_env_ids([env_id])
    return EXPERTS[task_name(env_id)]


__all__ = ["EXPERTS", "Expert", "ExpertOutcome", "Keypose", "expert_for", "task_name"]
