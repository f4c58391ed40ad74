"""The online world model's settings, one sub-config per stage, and its named presets.

Units: metres, seconds, radians; image sizes in px. ``small`` is the CPU-sized default (0.16-0.42 s per
update on 2 cores at 64x64 with the native rasteriser, by the machine; ``docs/world_model.md``, "Time per
update"); ``paper`` holds the paper's Appendix A.1 numbers. What each of ours' additions over the
paper's update does, and what it was measured to give, is in ``docs/world_model.md``.

Settings over a preset go by dotted path: ``world_model_config("small", {"update.velocity_iters": 50})``,
or ``--world-model-set update.velocity_iters=50`` on the command line.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from physmani_ms.config_overrides import apply_overrides, differences, parse_overrides
from physmani_ms.world_model.velocity_field import VelocityFieldConfig

FORECAST_VELOCITIES = ("field", "held", "track")


@dataclass(frozen=True)
class PropertyRates:
    """Adam learning rates of the Gaussians' properties, in the canonical stage and in the T'
    refinement of every update."""

    means: float = 5e-5
    log_scales: float = 3e-2
    quats: float = 2e-3
    opacity: float = 1e-1
    colors: float = 3e-2


@dataclass(frozen=True)
class CanonicalConfig:
    """The canonical stage at t = 0 (Appendix A.1): ``num_gaussians`` from the frame's depth,
    ``iters`` iterations of Eq. 4 on ``views`` random views each, one split at ``densify_at`` up to
    exactly ``densify_to``."""

    num_gaussians: int = 1500
    densify_to: int = 1800
    init_scale: float = 0.015  # m; the paper's 0.04 covers 2x more pixels per splat at 64 px
    min_per_label: int = 64  # Gaussians reserved for each segmentation id (0: uniform, as the paper)
    iters: int = 200
    densify_at: int = 150
    views: int = 2
    native_init: bool = True  # drawn from the frame's points at its own resolution (False: at image_size)
    register: bool = False  # moved by the ICP onto frame 0's points (not a clear gain, docs/world_model/experiments.md)
    offset_points: bool = True  # each id's ICP offset from frame 0's points is measured and taken off its later points


@dataclass(frozen=True)
class UpdateConfig:
    """Algorithm 1's update: T iterations on ``f_vel`` and the pose at t' through the integration,
    then T' iterations on every Gaussian property; the terms of ours in the velocity stage; and
    the checks that roll an update back."""

    velocity_iters: int = 7  # T (8 before round 16; docs/world_model/experiments.md)
    refine_iters: int = 2  # T'
    views: int = 2  # cameras per iteration, cycling through all of them
    integration_steps: int = 1  # RK2 steps per frame interval
    lr_velocity: float = 5e-3  # f_weight; f_code gets code_lr_ratio times this
    code_lr_ratio: float = 1.0
    lr_pose: float = 1e-4  # positions / rotations at t' while f_vel is fitted
    static_slot_bias: float = 2.0  # initial logit of f_vel's static slot over the K dynamic ones
    velocity_init_gain: float = 0.1  # scale of f_weight's initial output layer
    label_codes: bool = True  # velocity_field.LabelCodes: code logits per segmentation id
    lr_label_codes: float = 0.1
    lambda_points: float = 3.0  # weight of losses.point_loss (m); 0 = off
    points_per_iter: int = 4096  # observed points drawn per update for it
    lambda_rigidity: float = 10.0  # weight of losses.rigidity_loss (m); 0 = off
    rigidity_neighbours: int = 8  # k of the canonical same-id neighbourhoods
    velocity_window: int = 5  # committed past frames that f_vel must also carry; 0 = off
    lambda_history: float = 3.0  # weight of the history term (m)
    history_gaussians: int = 450  # the history term (and the refit) on a fixed random subset of this many Gaussians; 0 = all
    hold_still: bool = True  # ids a frame shows still since the model last took their motion are held (still_bodies.py; segmented frames)
    still_depth_tol: float = 0.002  # m; a pixel's depth change beyond this is evidence of motion
    still_fraction: float = 0.01  # an id is still with at most this fraction of its pixels in evidence ...
    still_min_pixels: int = 16  # ... and at least this many pixels seen
    divergence_factor: float = 20.0  # a loss over this times the update's first rolls it back
    max_speed: float = 10.0  # m/s; a Gaussian moved faster than this rolls the update back


@dataclass(frozen=True)
class RecoveryConfig:
    """After each update: collapse recovery and relocation, both by an ICP of each id's Gaussians
    onto its points (``recovery.py``)."""

    collapse_static: float = 0.99  # an id's mean static-slot weight above this is saturated ...
    collapse_error: float = 0.005  # m ... and collapsed if the ICP moves its Gaussians this far (mean)
    relocate_error: float = 0.001  # m; any other id the ICP moves this far (mean) is moved; 0 = off
    relocate_rotation: bool = True  # the ICP fits a rigid motion (False: a translation)
    max_spin: float = 2.0  # rad/s; the ICP turns an id by at most this times frame_dt per update
    icp_steps: int = 5  # of relocation, collapse recovery, canonical registration and point offsets
    icp_points: int = 512  # the recovery's ICP takes at most this many of each id's points, evenly spaced; 0 = all
    refit_iters: int | None = 2  # steps of f_vel on the history after a move; None = update.velocity_iters


@dataclass(frozen=True)
class WorldModelConfig:
    """Everything a :class:`~physmani_ms.world_model.online.WorldModel` is built from: the settings
    every stage shares, then one sub-config per stage (``lr``, ``canonical``, ``update``,
    ``recovery``) and ``f_vel``'s architecture (``velocity``)."""

    image_size: int | None = 64  # side in px the frames are resampled to; None keeps their resolution
    frame_dt: float = 0.05  # s between frames (ManiSkill's 20 Hz control)
    native_points: bool = True  # the point term and the ICP take the frame's points at its own resolution
    lambda_ssim: float = 0.2  # Eq. 4's D-SSIM weight
    depth_scale: float = 2.0  # m; depth / depth_scale enters the loss
    known_poses: bool = False  # the caller gives known bodies' poses (a robot's links), which move their Gaussians
    forecast_velocity: str = "track"  # "track": each id's tracked motion; "field": f_vel (the paper); "held": f_vel now
    compile: bool = False  # torch.compile the fixed-shape integration (CUDA graphs on CUDA)
    rasterizer: str | None = None  # rasterize()'s backend; None: gsplat on CUDA, native on CPU
    seed: int = 0
    lr: PropertyRates = field(default_factory=PropertyRates)
    canonical: CanonicalConfig = field(default_factory=CanonicalConfig)
    update: UpdateConfig = field(default_factory=UpdateConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    velocity: VelocityFieldConfig = field(default_factory=VelocityFieldConfig)

    def check(self) -> None:
        if self.forecast_velocity not in FORECAST_VELOCITIES:
            raise ValueError(f"unknown forecast_velocity {self.forecast_velocity!r}; allowed: {', '.join(FORECAST_VELOCITIES)}")
        if self.canonical.densify_to < self.canonical.num_gaussians:
            raise ValueError(f"canonical.densify_to={self.canonical.densify_to} is below "
                             f"canonical.num_gaussians={self.canonical.num_gaussians}")


PRESETS: dict[str, WorldModelConfig] = {
    "small": WorldModelConfig(),
    # The paper's Appendix A.1: 25k -> 30k Gaussians, 3500 canonical iterations (densified at
    # 3000) on one view each, T = 50, T' = 7, full resolution; none of small's four cuts for
    # the CPU (every view per iteration, the whole history term, the ICP on every point, the
    # refit in T steps).
    "paper": WorldModelConfig(
        image_size=None,
        canonical=CanonicalConfig(num_gaussians=25_000, densify_to=30_000, iters=3500, densify_at=3000, init_scale=0.04,
                                  min_per_label=0, views=1),
        update=UpdateConfig(velocity_iters=50, refine_iters=7, views=4, history_gaussians=0),
        recovery=RecoveryConfig(icp_points=0, refit_iters=None)),
}

# Settings over a preset that turn every one of ours' additions off, leaving the paper's update
# and its forecast through f_vel (known poses are off by default).
PAPER_UPDATE: dict[str, Any] = {
    "update.label_codes": False, "update.lambda_points": 0.0, "update.lambda_rigidity": 0.0,
    "update.velocity_window": 0, "update.hold_still": False, "recovery.relocate_error": 0.0, "canonical.register": False,
    "canonical.offset_points": False, "canonical.native_init": False, "forecast_velocity": "field",
}


SET_EXAMPLE = "update.velocity_iters=50"  # a valid --world-model-set pair, shown in errors


def world_model_from_flags(preset: str | None, pairs, saved: WorldModelConfig | None = None) -> WorldModelConfig:
    """The config of ``--world-model-preset`` and ``--world-model-set`` (``KEY=VALUE`` pairs by
    dotted path): the settings over the named preset, or over ``saved`` (a checkpoint's) where no
    preset is named."""
    base = world_model_config(preset) if preset is not None else saved
    config = apply_overrides(base, parse_overrides(pairs, SET_EXAMPLE))
    config.check()
    return config


def world_model_flags(config: WorldModelConfig) -> str:
    """The ``--world-model-preset`` and ``--world-model-set`` flags that give ``config``: over the
    preset it differs least from."""
    preset = min(PRESETS, key=lambda name: len(differences(config, PRESETS[name])))
    changed = differences(config, PRESETS[preset])
    pairs = " ".join(f"{key}={json.dumps(value)}" for key, value in changed.items())
    return f"--world-model-preset {preset}" + (f" --world-model-set {pairs}" if pairs else "")


def world_model_config(preset: str = "small", overrides: Mapping[str, Any] | None = None) -> WorldModelConfig:
    """The named preset with ``overrides`` (dotted paths) set, checked."""
    if preset not in PRESETS:
        raise ValueError(f"unknown world-model preset {preset!r}; allowed: {', '.join(PRESETS)}")
    config = apply_overrides(PRESETS[preset], overrides or {})
    config.check()
    return config
