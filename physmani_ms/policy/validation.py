"""Validation of the timed action: a policy's waypoints against the demos', on val samples drawn
once, beside the reference predictors (``references.py``).

- Samples: ``count`` of the split's frames (``DemoDataset`` samples: its rendered frames, every
  10 steps by default), drawn uniformly without replacement by a generator of a fixed seed, so
  every validation of a run, and every run on the same split, scores the same steps.
- Errors per waypoint j (offset k = j + 1 for ``chunk``): position ``|p - p*|`` (cm), rotation
  the angle between the quaternions (deg), openness the share of agreeing commands; the mean
  over samples and waypoints, and per index (``per_waypoint``). ``keypose`` adds
  ``offset_steps``, the mean absolute error of the step offset.
- The policy's noise: one generator seeded with :data:`VAL_SEED` per validation, so that it
  is deterministic; no velocity dropout (``ActionPolicy.select_action`` has none).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from physmani_ms.policy.references import REFERENCES, ReferencePredictors, quaternion_angles, sample_states

VAL_SEED = 1234


def draw_samples(total: int, count: int, seed: int = VAL_SEED) -> list[int]:
    """``min(count, total)`` sample indices of ``range(total)``, uniform without replacement, sorted."""
    order = torch.randperm(total, generator=torch.Generator().manual_seed(seed))[:count]
    return sorted(order.tolist())


def waypoint_errors(predicted: np.ndarray, target: np.ndarray, predicted_offsets: np.ndarray | None = None,
                    target_offsets: np.ndarray | None = None) -> dict:
    """Errors of waypoints ``predicted`` against ``target`` [N, J, 8] (see the module docstring);
    with both offsets [N, J], ``offset_steps`` too."""
    predicted, target = np.asarray(predicted, dtype=np.float64), np.asarray(target, dtype=np.float64)
    position = 100 * np.linalg.norm(predicted[..., :3] - target[..., :3], axis=-1)
    rotation = np.degrees(quaternion_angles(predicted[..., 3:7], target[..., 3:7]))
    openness = (predicted[..., 7] > 0.5) == (target[..., 7] > 0.5)
    out = dict(position_cm=float(position.mean()), rotation_deg=float(rotation.mean()), openness=float(openness.mean()),
               per_waypoint=dict(position_cm=position.mean(0).tolist(), rotation_deg=rotation.mean(0).tolist()))
    if predicted_offsets is not None and target_offsets is not None:
        out["offset_steps"] = float(np.abs(np.asarray(predicted_offsets) - np.asarray(target_offsets)).mean())
    return out


def chunk_offsets(waypoints: np.ndarray) -> np.ndarray:
    """The step offsets [N, J] of chunks ``waypoints`` [N, J, 8]: 1 ... J in every row."""
    return np.broadcast_to(np.arange(1, waypoints.shape[1] + 1), waypoints.shape[:2]).copy()


def targets(labels: list[dict], action: str) -> tuple[np.ndarray, np.ndarray]:
    """The waypoints [N, J, 8] and offsets [N, J] of samples' ``labels`` (``DemoDataset.labels``)
    for ``action`` (``chunk``: offsets 1 ... J; ``keypose``: the next keypose and its offset, J = 1)."""
    if action == "chunk":
        waypoints = np.stack([lab["waypoints"] for lab in labels])
        return waypoints, chunk_offsets(waypoints)
    return (np.stack([lab["next_keyposes"][:1] for lab in labels]),
            np.stack([lab["keypose_offsets"][:1] for lab in labels]))


def policy_predictions(model, dataset, indices: list[int], batch_size: int, device, make_batch) -> tuple:
    """``model``'s ``(waypoints [N, J, 8], offsets [N, J])`` on ``indices``, batched as
    ``batch_size`` with noise from one generator seeded :data:`VAL_SEED`; the batches' labels
    (:func:`targets`' form); and the ms per sample."""
    generator = torch.Generator().manual_seed(VAL_SEED)
    predicted, truth, seconds = [], [], 0.0
    for first in range(0, len(indices), batch_size):
        batch = make_batch(dataset, indices[first:first + batch_size], device, model.config)
        start = time.perf_counter()
        w, k = model.select_action(batch.obs, batch.instructions, generator)
        seconds += time.perf_counter() - start
        predicted.append((w.cpu().numpy(), k.cpu().numpy()))
        labels = batch.waypoints.cpu().numpy()
        truth.append((labels, chunk_offsets(labels) if batch.offsets is None else batch.offsets.cpu().numpy()[:, None]))
    stacked = [np.concatenate([part[i] for part in rows]) for rows in (predicted, truth) for i in (0, 1)]
    return (*stacked, 1000 * seconds / max(1, len(indices)))


def reference_errors(train_set, train_indices: list[int], val_set, val_indices: list[int],
                     progress: bool = True) -> dict:
    """Each reference predictor (:data:`~physmani_ms.policy.references.REFERENCES`), fitted on
    the train samples ``train_indices``, scored on the val samples ``val_indices``."""
    train_labels = [train_set.labels(i) for i in train_indices]
    val_labels = [val_set.labels(i) for i in val_indices]
    fitted = ReferencePredictors(sample_states(train_set, train_indices, train_labels, progress),
                                 *targets(train_labels, train_set.action))
    truth, offsets = targets(val_labels, val_set.action)
    predicted = fitted.predict(sample_states(val_set, val_indices, val_labels, progress), offsets)
    return {name: waypoint_errors(predicted[name], truth) for name in REFERENCES}
