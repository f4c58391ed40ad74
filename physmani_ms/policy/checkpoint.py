"""The policy's checkpoints: ``{"config": PolicyConfig.to_dict(), "model": state dict, "tasks":
[env ids], ...}`` written atomically by ``torch.save``, and read back with a one-line error for a
file that is not one. Training adds its optimiser state, step and log (``train.py``)."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from physmani_ms.atomic_io import atomic_path
from physmani_ms.policy.config import PolicyConfig
from physmani_ms.policy.model import ActionPolicy


def save_checkpoint(path: Path, state: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    """A checkpoint dict; a one-line ValueError if the file is missing or not one."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        PolicyConfig.from_dict(state["config"])
        missing = sorted({"model", "tasks"} - set(state))
    except (KeyError, TypeError, RuntimeError, EOFError, OSError, pickle.UnpicklingError) as err:
        raise ValueError(f"{str(path)!r} is not a physmani-ms policy checkpoint ({type(err).__name__})") from None
    if missing:
        raise ValueError(f"{str(path)!r} is not a physmani-ms policy checkpoint (no {', '.join(missing)})")
    return state


def load_policy(path: Path | dict) -> ActionPolicy:
    """The model of a checkpoint file, or of a checkpoint dict already loaded, in eval mode."""
    state = load_checkpoint(path) if not isinstance(path, dict) else path
    model = ActionPolicy(PolicyConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()
