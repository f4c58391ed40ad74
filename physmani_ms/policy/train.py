"""``physmani-ms train``: multi-task training of the timed-action policy on demo datasets.

``RUN/`` holds
- ``last.pt``: a ``torch.save`` dict ``{config, env_ids (as asked), episodes (train, val per
  task; None: all), train_samples (their count, ``extra_data``'s included), tasks (trained on),
  step, model, optimizer, rng, order, log, best_val}``, written atomically every
  ``checkpoint_every`` steps and at the end; ``--resume`` continues from it, and a resumed run
  ends with the same weights as an uninterrupted one (the batch order and the flow noise come
  from one torch generator whose state is saved, with the rest of the epoch's order);
- ``checkpoints/step_XXXXXXX.pt``: the same, the last 5 checkpoints (for the paper's best 3
  of the last 5, ``physmani-ms eval-checkpoints``);
- ``best.pt``: the same, at the lowest validation position error so far (validation every
  ``val_every`` steps on ``val_samples`` frames of the ``val`` split, ``validation.py``: fixed
  samples, fixed noise, no velocity dropout);
- ``log.json``: ``{"train": [{step, loss, position, rotation, openness[, offset]}], "val":
  [{step, loss, position_cm, rotation_deg, openness}], "validation": {"step", "policy": {...},
  "references": {"hold": {...}, "tcp_velocity", "mean", "target_offset", "target_velocity"}}}``,
  the last once training ends: ``best.pt``'s waypoint errors and each reference predictor's
  (``references.py``, fitted on the train split) on the same val samples, each with
  ``position_cm``, ``rotation_deg``, ``openness`` and ``per_waypoint`` (the policy also
  ``ms_per_sample``); and ``loss.png``.

Samples are ``DemoDataset``'s samples of the config's ``action`` (the observation at a rendered
step t, the proprioception at t - 2q, t - q and t, and the chunk of the J commanded targets of
steps t + 1 ... t + J, or the next keypose and its offset) turned into :class:`PolicyObservation` by
:func:`from_keyframe`. On CUDA the step runs
under bf16 autocast; gradients are clipped to ``grad_clip`` everywhere. Under ``torchrun`` it is
data-parallel (``distributed.py``): ``batch_size`` is the global batch, and rank 0 writes the run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.data.dataset import DemoDataset
from physmani_ms.figures import pyplot, save_png
from physmani_ms.policy import distributed
from physmani_ms.policy.augmentation import apply_motions, draw_motions
from physmani_ms.policy.checkpoint import load_checkpoint, load_policy, save_checkpoint
from physmani_ms.policy.config import PolicyConfig
from physmani_ms.policy.features import load_features, write_oracle_features, write_world_model_features
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.observation import PolicyObservation, from_keyframe
from physmani_ms.policy.validation import (VAL_SEED, draw_samples, policy_predictions, reference_errors,
                                           waypoint_errors)

SEED = 0
KEEP_CHECKPOINTS = 5  # the paper's protocol reads the last 5
REFERENCE_TRAIN_SAMPLES = 4096
"""Train samples (drawn uniformly) the reference predictors' means are fitted on."""
STAGE2_ADDS = ("future.", "probe_lateral.")
"""What stage 2 may add to its stage-1 backbone, new at lr: the future-aware module, and
``probe_stride``'s zero-initialised lateral (its probes then start as the backbone's)."""


@dataclass
class Batch:
    obs: PolicyObservation
    instructions: list[str]
    waypoints: torch.Tensor  # [B, J, 8]
    offsets: torch.Tensor | None  # [B] keypose step offsets; None for chunks
    targets: torch.Tensor | None = None  # [B, 7] the moving target's pose (p, wxyz), with config.target_weight
    grasp_targets: torch.Tensor | None = None  # [B, 7] the body to grasp's pose, with config.phase_origin
    grasp_sent: torch.Tensor | None = None  # [B] bool, a close command sent by step t, with config.phase_origin


def make_batch(dataset: DemoDataset, indices: list[int], device: torch.device,
               config: PolicyConfig | None = None) -> Batch:
    """The samples ``indices`` as one batch; with ``config``'s dynamics their cached features."""
    samples = [dataset[i] for i in indices]
    obs = PolicyObservation.stack([from_keyframe(s) for s in samples])
    if config is not None and config.dynamics != "none":
        feats = [load_features(*dataset.samples[i][:2], s["step"], config.dynamics, config.world_model)
                 for i, s in zip(indices, samples)]
        obs.gaussians = torch.stack([g for g, _ in feats]).float()
        obs.components = torch.stack([c for _, c in feats]).float()
    obs = obs.to(device)
    offsets = None
    if dataset.action == "chunk":
        waypoints = np.stack([s["waypoints"] for s in samples])
    else:
        waypoints = np.stack([s["next_keyposes"][:1] for s in samples])
        offsets = torch.as_tensor(np.stack([s["keypose_offsets"][0] for s in samples]), device=device)
    targets = grasp_targets = grasp_sent = None
    pose = lambda key: torch.as_tensor(np.stack([s[key] for s in samples]), dtype=torch.float32, device=device)  # noqa: E731
    if config is not None and config.target_weight > 0:
        targets = pose("target_pose")
    if config is not None and config.phase_origin:
        grasp_targets = pose("grasp_pose")
        grasp_sent = torch.as_tensor([s["grasp_sent"] for s in samples], device=device)
    return Batch(obs, [s["instruction"] for s in samples], torch.as_tensor(waypoints, dtype=torch.float32, device=device),
                 offsets, targets, grasp_targets, grasp_sent)


def demo_split(config: PolicyConfig, data: Path | list[Path], split: str, env_ids: list[str], episodes: int | None) -> DemoDataset:
    """The samples of ``split`` that ``config`` trains on: its action, horizon and query spacing."""
    return DemoDataset(data, split, env_ids or None, config.action,
                       horizon=config.horizon if config.action == "chunk" else 1, query_every=config.query_every,
                       episodes=episodes)


def write_features(config: PolicyConfig, samples: list[tuple[Path, str, int]], progress: bool = True) -> list[dict]:
    """The dynamics feature caches of the episodes of ``samples`` (``DemoDataset.samples``),
    for ``config``'s source, where missing; returns the world-model cost per computed episode."""
    episodes: dict[Path, set[int]] = {}
    for task_dir, name, _ in samples:
        episodes.setdefault(task_dir, set()).add(int(name.removeprefix("traj_")))
    costs = []
    for task_dir, ids in sorted(episodes.items()):
        if config.dynamics == "oracle":
            write_oracle_features(task_dir, config.dynamics_points, progress)
        elif config.dynamics == "world_model":
            costs += write_world_model_features(task_dir, config.world_model, sorted(ids), progress)
    return costs


def _param_groups(model: torch.nn.Module, lr: float, inherited: set[str] = frozenset(),
                  inherited_scale: float = 1.0) -> list[dict]:
    """AdamW groups as 3DFA: no weight decay on norms and biases; parameters named in
    ``inherited`` (stage 2) at ``inherited_scale`` x lr."""
    groups: dict[tuple[bool, bool], list] = {}
    for name, param in model.named_parameters():
        groups.setdefault((param.ndim < 2 or "norm" in name, name in inherited), []).append(param)
    return [dict(params=params, weight_decay=0.0 if plain else 5e-4, peak_lr=lr * (inherited_scale if old else 1.0),
                 lr=lr * (inherited_scale if old else 1.0)) for (plain, old), params in sorted(groups.items())]


def set_learning_rate(optimizer: torch.optim.Optimizer, step: int, warmup_steps: int) -> None:
    """Each group's rate for training step ``step`` (0-based): its peak, ramped linearly over
    the first ``warmup_steps``."""
    scale = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    for group in optimizer.param_groups:
        group["lr"] = group["peak_lr"] * scale


def validation_loss(model: ActionPolicy, dataset: DemoDataset, indices: list[int], batch_size: int, device) -> float:
    """Mean loss over ``indices``, with noise from a fixed seed (comparable across steps) and
    every sample's velocities kept (no dropout)."""
    generator = torch.Generator().manual_seed(VAL_SEED)
    total = 0.0
    with torch.no_grad():
        for first in range(0, len(indices), batch_size):
            rows = indices[first:first + batch_size]
            batch = make_batch(dataset, rows, device, model.config)
            noise = dict(model.draw_noise(len(rows), generator), keep=torch.ones(len(rows), dtype=torch.bool))
            loss, _ = model(batch.obs, batch.instructions, batch.waypoints, noise, batch.offsets)
            total += float(loss) * len(rows)
    return total / len(indices)


def policy_errors(model: ActionPolicy, dataset: DemoDataset, indices: list[int], batch_size: int, device) -> dict:
    """``model``'s waypoint errors on the samples ``indices`` (``validation.py``), and its
    inference time per sample (``ms_per_sample``, batched as ``batch_size``)."""
    predicted, offsets, truth, truth_offsets, ms = policy_predictions(model, dataset, indices, batch_size, device,
                                                                      make_batch)
    keypose = dataset.action == "keypose"
    return dict(waypoint_errors(predicted, truth, offsets if keypose else None, truth_offsets if keypose else None),
                ms_per_sample=ms, samples=len(indices))


def backbone_config(init: Path) -> PolicyConfig:
    """The config the stage-1 backbone at ``init`` was trained with (its preset, action and every
    ``--set``): stage 2's, before its own settings go over it."""
    return PolicyConfig.from_dict(load_checkpoint(init)["config"])


def train(config: PolicyConfig, data: Path, env_ids: list[str], run: Path, resume: bool = False,
          progress: bool = True, stop_after: int | None = None, init: Path | None = None,
          episodes: tuple[int | None, int | None] = (None, None), extra_data: list[Path] = ()) -> dict:
    """Train (or resume) into ``run``; returns the log. ``extra_data``: more dataset roots whose
    train splits join ``data``'s (a DAgger collection, ``data/dagger.py``); validation stays on
    ``data``'s val split. ``init``: stage 2, start from a stage-1
    (``dynamics="none"``) checkpoint's weights, with the inherited parameters at
    ``inherited_lr_scale`` x lr and those it adds (:data:`STAGE2_ADDS`) at lr (with ``dynamics="none"``:
    the backbone fine-tuned alone, a control). ``episodes``: the first
    (train, val) episodes per task of those splits (None: all). ``stop_after`` ends the run after
    that many steps of this call (a stand-in for a killed run, for tests)."""
    config.check()
    run = Path(run)
    ranks = distributed.start(config.batch_size)
    device = ranks.device
    train_set = demo_split(config, [data, *extra_data], "train", env_ids, episodes[0])
    val_set = demo_split(config, data, "val", env_ids, episodes[1])
    val_indices = draw_samples(len(val_set), config.val_samples)
    episodes = list(episodes)
    if len(train_set) == 0:
        raise ValueError(f"no training samples under {str(data)!r} for {env_ids or 'any task'}")
    tasks = sorted({task_dir.name for task_dir, _, _ in train_set.samples})
    if ranks.main:
        write_features(config, train_set.samples + val_set.samples, progress)
    ranks.barrier()
    torch.manual_seed(SEED)
    model = ActionPolicy(config).to(device)
    inherited: set[str] = set()
    if init is not None:
        stage1 = load_checkpoint(init)
        if stage1["config"]["dynamics"] != "none":
            raise ValueError(f"--init {str(init)!r}: stage 2 starts from a dynamics='none' backbone; "
                             f"it is dynamics={stage1['config']['dynamics']!r}")
        missing, unexpected = model.load_state_dict(stage1["model"], strict=False)
        if unexpected or any(not k.startswith(STAGE2_ADDS) for k in missing):
            raise ValueError(f"--init {str(init)!r} is a backbone of another shape (dim, layers); train it with this preset")
        inherited = set(stage1["model"])
    net = ranks.wrap(model)
    optimizer = torch.optim.AdamW(_param_groups(model, config.lr, inherited, config.inherited_lr_scale),
                                  betas=(0.9, 0.95))
    generator = torch.Generator().manual_seed(SEED)
    step, log, best_val, order = 0, dict(train=[], val=[]), float("inf"), []  # best_val: position cm
    last = run / "last.pt"
    if resume and last.exists():
        state = load_checkpoint(last)
        same = lambda c: {k: v for k, v in c.items() if k != "steps"}  # noqa: E731  (a run may be extended)
        # Through from_dict: settings added since the run was saved take their defaults there.
        saved = {**same(PolicyConfig.from_dict(state["config"]).to_dict()), "env_ids": state["env_ids"], "episodes": state.get("episodes", [None, None]),
                 "train samples": state.get("train_samples", len(train_set))}
        asked = {**same(config.to_dict()), "env_ids": list(env_ids), "episodes": episodes, "train samples": len(train_set)}
        if saved != asked:
            changed = next(k for k in asked if saved.get(k) != asked[k])
            raise ValueError(f"{str(last)!r} was trained with another {changed}; resume with the same settings "
                             "or use another --out")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["rng"])
        step, log, best_val, order = state["step"], state["log"], state["best_val"], state["order"]
    elif not resume and last.exists():
        raise ValueError(f"{str(run)!r} already holds a run; pass --resume to continue it or use another --out")

    def checkpoint() -> dict:
        return dict(config=config.to_dict(), env_ids=list(env_ids), episodes=episodes, train_samples=len(train_set),
                    tasks=tasks, step=step, model=model.state_dict(),
                    optimizer=optimizer.state_dict(), rng=generator.get_state(), order=order, log=log,
                    best_val=best_val)

    bar = tqdm(total=config.steps, initial=step, desc="train", disable=not (progress and ranks.main))
    taken = 0
    try:
        while step < config.steps and (stop_after is None or taken < stop_after):
            while len(order) < config.batch_size:  # a split smaller than a batch repeats within it
                order += torch.randperm(len(train_set), generator=generator).tolist()
            indices, order = order[:config.batch_size], order[config.batch_size:]
            rows = ranks.rows(config.batch_size)  # this rank's share of the global batch and its noise
            noise = {k: v[rows] for k, v in model.draw_noise(config.batch_size, generator).items()}
            batch = make_batch(train_set, indices[rows], device, config)
            if config.augment_yaw or config.augment_shift:
                motions = draw_motions(config.batch_size, config.augment_yaw, config.augment_shift, generator)
                centre = tuple(sum(bounds) / 2 for bounds in config.workspace[:2])
                labelled = [k for k in ("targets", "grasp_targets") if getattr(batch, k) is not None]
                batch.obs, batch.waypoints, bodies = apply_motions(
                    batch.obs, batch.waypoints, {k: v[rows] for k, v in motions.items()}, centre,
                    torch.stack([getattr(batch, k) for k in labelled], dim=1) if labelled else None)
                for i, k in enumerate(labelled):
                    setattr(batch, k, bodies[:, i])
            model.train()
            set_learning_rate(optimizer, step, config.warmup_steps)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
                loss, parts = net(batch.obs, batch.instructions, batch.waypoints, noise, batch.offsets,
                                  None if batch.targets is None else batch.targets[:, :3],
                                  None if batch.grasp_targets is None else batch.grasp_targets[:, :3], batch.grasp_sent)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            step, taken = step + 1, taken + 1
            values = ranks.mean([float(loss.detach()), *parts.values()])  # over the global batch
            log["train"].append(dict(step=step, **dict(zip(["loss", *parts], values))))
            bar.update(1)
            bar.set_postfix(loss=f"{log['train'][-1]['loss']:.3f}")
            if not ranks.main:
                continue
            if step % config.val_every == 0 or step == config.steps:
                model.eval()
                if val_indices:
                    errors = policy_errors(model, val_set, val_indices, config.batch_size, device)
                    log["val"].append(dict(step=step, loss=validation_loss(model, val_set, val_indices, config.batch_size,
                                                                           device),
                                           **{k: errors[k] for k in ("position_cm", "rotation_deg", "openness")}))
                    if errors["position_cm"] < best_val:
                        best_val = errors["position_cm"]
                        save_checkpoint(run / "best.pt", checkpoint())
            if step % config.checkpoint_every == 0 or step == config.steps:
                state = checkpoint()
                save_checkpoint(last, state)
                save_checkpoint(run / "checkpoints" / f"step_{step:07d}.pt", state)
                for old in sorted((run / "checkpoints").glob("step_*.pt"))[:-KEEP_CHECKPOINTS]:
                    old.unlink()
                write_log(run, log)
    finally:
        bar.close()
        distributed.stop(ranks)
    if ranks.main and step == config.steps and val_indices and log.get("validation", {}).get("step") != step:
        train_indices = draw_samples(len(train_set), REFERENCE_TRAIN_SAMPLES, SEED)
        log["validation"] = dict(
            step=step, policy=policy_errors(load_policy(run / "best.pt").to(device), val_set, val_indices,
                                            config.batch_size, device),
            references=reference_errors(train_set, train_indices, val_set, val_indices, progress))
        write_log(run, log)
    return log


def write_log(run: Path, log: dict) -> None:
    """``log.json`` and ``loss.png`` (train loss per step, validation loss), atomically."""
    write_text_atomic(Path(run) / "log.json", json.dumps(log, indent=1) + "\n")
    fig, ax = pyplot().subplots(figsize=(6, 3.5))
    ax.plot([e["step"] for e in log["train"]], [e["loss"] for e in log["train"]], lw=0.8, label="train")
    if log["val"]:
        ax.plot([e["step"] for e in log["val"]], [e["loss"] for e in log["val"]], "o-", label="val")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (30 L1 pos + 10 L1 rot + BCE open)")
    ax.set_yscale("log")
    ax.legend()
    save_png(fig, Path(run) / "loss.png")
