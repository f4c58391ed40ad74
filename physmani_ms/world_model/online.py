"""PhysMani's online world model (paper Sec. 3.2, Algorithm 1, Appendix A.1 and A.3).

A streaming API over ManiSkill's ``obs_mode="pointcloud"`` observations, or posed multi-camera
RGB-D frames (:class:`RGBDFrame`) for those who render images only:

    model = WorldModel(PRESETS["small"])
    model.fit_canonical(obs0)              # t = 0: canonical Gaussians, count fixed afterwards
    report = model.update(obs, t)          # advance t' -> t with f_vel, T + T' iterations
    g, V = model.velocity_components()     # positions [N, 3] (m), V_t [N, 6] (m/s, rad/s)
    future = model.predict(10)             # 10 Forecasts, one per frame interval ahead
    view = model.render(future[-1])        # Render of a forecast (or of the current state)

Times are seconds of sim time since the canonical frame. Frames are resampled to the preset's
``image_size`` (side, px) before fitting, so that the model's cameras are the frame's cameras
at that resolution (:meth:`WorldModel.prepare`); the point term and the ICP below take the
frame's points at its own resolution (``native_points``, :meth:`WorldModel.seen_points`).

Canonical stage: N Gaussians from the frame's depth (Appendix A.1; with ``native_init``, its
points at the frame's own resolution, below), ``canonical_iters``
iterations of Eq. 4 on ``canonical_views`` random views each, and at ``densify_at`` one split
of the Gaussians with the largest accumulated position gradients, so that exactly
``densify_to`` remain. The count never changes after that, so every update has static shapes.

Update (Algorithm 1): the Gaussians at t' are carried to t by RK2 through ``f_vel``; then
``velocity_iters`` (T) iterations optimise ``f_vel`` and the positions and rotations at t'
through that integration, and ``refine_iters`` (T') iterations refine every Gaussian property at
t with ``f_vel`` frozen. A non-finite loss or parameter, a loss over ``divergence_factor``
times the update's first loss, or a Gaussian moved faster than ``max_speed`` rolls the whole
model back to its state before the update; the returned :class:`UpdateReport` says so and
``model.rollbacks`` counts it.

Ours over the paper's update (each measured alone in ``benchmarks/world_model.py``), all of them
using the segmentation ids that the Gaussians keep from the frame they were made from:
- ``label_codes``: code logits learned per segmentation id (:class:`LabelCodes`) and added to
  ``f_code``'s, so that one body's Gaussians choose their velocity slots together; f_code alone
  has to tell the moving cube from the table under it through the encoding of g_0;
- ``lambda_points``: in the velocity stage, the mean distance from the frame's back-projected
  points to the nearest integrated Gaussian of the same id (:func:`losses.point_loss`), a pull
  that, unlike the photometric loss, does not fade for sub-pixel motion of a small target;
- ``lambda_rigidity``: each Gaussian's distances to its k nearest same-id Gaussians at the
  canonical frame are kept (:func:`losses.rigidity_loss`; PhysMani's code has a kNN term too);
- ``velocity_window`` (5 frames): in the velocity stage, f_vel must also carry the oldest
  of the model's committed states of the last ``velocity_window`` frames through each later one
  (:meth:`WorldModel._history_loss`, weight ``lambda_history``), so that the velocity it holds,
  and forecasts with, is that of the recent track rather than of one noisy frame interval;
- ``known_poses`` (off by default; the caller must then give poses): the Gaussians of bodies whose
  poses are known, a robot's links, move rigidly with them instead of through f_vel, and
  forecasts hold them (:meth:`WorldModel.update`);
- collapse recovery: after each update, a segmentation id whose Gaussians sit on the static
  slot (weight over ``collapse_static``) while an ICP onto its points (below) moves them more
  than ``collapse_error`` has its codes reset and its Gaussians moved onto its points
  (:meth:`WorldModel.recover_lost`); ``UpdateReport.collapsed`` names the ids and
  ``model.collapses`` counts them;
- relocation (``relocate_error``): after each update, any other id not on the static slot whose
  Gaussians a rigid ICP onto its points (``relocate_steps`` steps of :func:`rigid_fit`; with
  ``relocate_rotation=False`` in translation only) moves more than ``relocate_error`` (a grasped
  cube lifted faster than f_vel follows, a turning branch whose turn f_vel misses) is left where
  the ICP moved it; that becomes the committed present, and f_vel is refitted to the history
  with the catch-up in it, so that it holds the track's velocity (:meth:`WorldModel.recover_lost`);
  ``UpdateReport.relocated`` names the ids and ``model.relocations`` counts them;
- the ICP of both (:meth:`WorldModel._icp`) turns an id by at most ``max_spin`` x ``frame_dt``
  per update: a thin or symmetric body's few points leave big turns about its axes open, and
  unbounded fits turned Place Cup's branch by 1-3 rad within 20 updates;
- ``register_canonical`` (off by default): the canonical Gaussians of each id are moved by the
  same ICP onto frame 0's points, so that the photometric fit's few-mm offset of a small body
  from its points is not taken out, later, as a motion;
- ``offset_points`` (on by default): the other way round, each id's points are
  shifted by that offset (:meth:`WorldModel._point_offsets`, measured once at the canonical
  frame, and turned with the body since, :meth:`WorldModel._offsets_now`) before the point term
  and the ICP compare them with its Gaussians, which stay where the photometric fit put them;
  with it, relocation runs at 1 mm (``docs/world_model/experiments.md``);
- ``native_init`` (on by default): the canonical Gaussians are drawn from the
  frame's points at its own resolution, not at ``image_size``, so that a small body gets its
  ``min_per_label`` Gaussians (Place Cup's branch: 20 from its pixels at 64 px, 59 at 128 px);
  with 20, the ICP along the thin branch is nearly free over +-4 mm and it slid about 1 cm;
- ``forecast_velocity="track"`` (the default; the paper's is ``"field"``): forecasts move each id
  at the constant rigid velocity of its own committed track over the history
  (:meth:`WorldModel.track_twists`), not through f_vel, which forecast worse than that track's
  own extrapolation on every expert stream measured (README); f_vel still makes every update
  and gives the velocity components.

``compile=True`` wraps the fixed-shape part of an iteration (the integration through
``f_weight`` and the basis, given the iteration's ``f_code`` weights, computed once per
iteration) in ``torch.compile``; on CUDA with ``mode="reduce-overhead"``, i.e. CUDA graphs. The
rasteriser's CPU path has data-dependent pair counts and stays eager.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch

from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame
from physmani_ms.world_model.ground_truth import quat_wxyz_to_matrix
from physmani_ms.world_model.integrator import integrate, quat_multiply
from physmani_ms.world_model.losses import (nearest_same_label, point_loss, render_loss, rigidity_loss,
                                            rigidity_neighbours)
from physmani_ms.world_model.rasterizer import Render, render
from physmani_ms.world_model.rigid_fit import rigid_fit
from physmani_ms.world_model.velocity_field import LabelCodes, VelocityField, VelocityFieldConfig

log = logging.getLogger(__name__)


FORECAST_VELOCITIES = ("field", "held", "track")


@dataclass(frozen=True)
class WorldModelConfig:
    num_gaussians: int = 1500
    init_scale: float = 0.015  # m; the paper's 0.04 covers 2x more pixels per splat at 64 px
    min_per_label: int = 64  # Gaussians reserved for each segmentation id (0: uniform as the paper)
    densify_to: int = 1800
    canonical_iters: int = 200
    densify_at: int = 150
    canonical_views: int = 2
    velocity_iters: int = 8  # T
    refine_iters: int = 2  # T'
    update_views: int = 4
    image_size: int | None = 64  # side in px; None keeps the frames' own resolution
    frame_dt: float = 0.05  # s between frames (ManiSkill's 20 Hz control)
    integration_steps: int = 1  # RK2 steps per frame interval
    lambda_ssim: float = 0.2
    depth_scale: float = 2.0  # m; depth / depth_scale enters the loss
    lr_means: float = 5e-5
    lr_log_scales: float = 3e-2
    lr_quats: float = 2e-3
    lr_opacity: float = 1e-1
    lr_colors: float = 3e-2
    lr_velocity: float = 5e-3  # f_weight; f_code gets code_lr_ratio times this
    code_lr_ratio: float = 1.0
    static_slot_bias: float = 2.0  # initial logit of f_vel's static slot over the K dynamic ones
    velocity_init_gain: float = 0.1  # scale of f_weight's initial output layer
    lr_pose_in_velocity_stage: float = 1e-4  # positions / rotations at t' while f_vel is fitted
    # Ours over the paper (README, benchmarks/world_model.py measures each alone):
    label_codes: bool = True  # velocity_field.LabelCodes: per-segmentation-id code logits
    lr_label_codes: float = 0.1
    lambda_points: float = 3.0  # weight of losses.point_loss (m) in the velocity stage; 0 = off
    points_per_iter: int = 4096  # observed points drawn per update for it
    lambda_rigidity: float = 10.0  # weight of losses.rigidity_loss (m) in the velocity stage; 0 = off
    rigidity_neighbours: int = 8  # k of the canonical same-label neighbourhoods
    known_poses: bool = False  # fit_canonical/update get known bodies' poses (the robot's links), which move their Gaussians
    velocity_window: int = 5  # frames of the model's own committed past that f_vel must also carry; 0 = off
    lambda_history: float = 3.0  # weight of the history term (m), with velocity_window > 0
    divergence_factor: float = 20.0
    max_speed: float = 10.0  # m/s; an update that moves a Gaussian faster than this diverged
    forecast_velocity: str = "track"  # "track": each body's tracked motion (WorldModel.track_twists); "field": f_vel at the future times (the paper); "held": at the present
    collapse_static: float = 0.99  # a label's mean static-slot weight above this is saturated ...
    collapse_error: float = 0.005  # m ... and collapsed if the ICP onto its points moves its Gaussians this far (mean)
    relocate_error: float = 0.001  # m; an id whose Gaussians the ICP moves this far (mean) onto its points is moved; 0 = off
    relocate_rotation: bool = True  # relocation fits a rigid motion (False: a translation)
    max_spin: float = 2.0  # rad/s; the ICP turns an id by at most this times frame_dt per update (a thin or symmetric body's points leave big turns open)
    relocate_steps: int = 5  # ICP steps of relocation, of collapse recovery and of register_canonical
    native_points: bool = True  # the point term and the ICP take the frame's points at its own resolution (False: at image_size)
    native_init: bool = True  # the canonical Gaussians are drawn from the frame's points at its own resolution (False: at image_size)
    register_canonical: bool = False  # the canonical Gaussians are moved by the ICP onto frame 0's points (README: not a clear gain)
    offset_points: bool = True  # each id's points are shifted by its Gaussians' ICP offset from frame 0's points before the point term and the ICP take them
    compile: bool = False
    rasterizer: str | None = None  # rasterize()'s backend; None: gsplat on CUDA, native on CPU
    seed: int = 0
    velocity: VelocityFieldConfig = field(default_factory=VelocityFieldConfig)


PRESETS: dict[str, WorldModelConfig] = {
    # 2 CPU cores: about 0.4-0.6 s per update at 64x64 with the native rasteriser (README;
    # benchmarks/world_model.py).
    "small": WorldModelConfig(),
    # The paper's Appendix A.1: 25k -> 30k Gaussians, 3500 canonical iterations (densified at
    # 3000) on one view each, T = 50, T' = 7, full resolution.
    "paper": WorldModelConfig(num_gaussians=25_000, densify_to=30_000, canonical_iters=3500, densify_at=3000,
                              init_scale=0.04, min_per_label=0, canonical_views=1, velocity_iters=50, refine_iters=7, image_size=None),
}


# Settings over a preset that turn every one of ours' additions off, leaving the paper's update
# and its forecast through f_vel (known poses are off by default): preset("small", **PAPER_UPDATE).
PAPER_UPDATE = dict(label_codes=False, lambda_points=0.0, lambda_rigidity=0.0, velocity_window=0, relocate_error=0.0,
                    register_canonical=False, offset_points=False, native_init=False, forecast_velocity="field")


def preset(name: str, **overrides) -> WorldModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown world-model preset {name!r}; allowed: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


def resample(frame: RGBDFrame, image_size: int | None) -> RGBDFrame:
    """``frame`` at ``image_size`` x ``image_size`` px (None: as it is)."""
    if image_size is None:
        return frame
    width, height = frame.size
    if width != height or width % image_size:
        raise ValueError(f"image_size={image_size} must divide the square frame side; the frame is {width}x{height}")
    return frame.downsample(width // image_size)


def _as_frame(frame: RGBDFrame | dict) -> RGBDFrame:
    """``frame`` as an :class:`RGBDFrame`: as it is, or built from ManiSkill's
    ``obs_mode="pointcloud"`` observation dict of one env."""
    return RGBDFrame.from_maniskill_pointcloud(frame) if isinstance(frame, dict) else frame


def _quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    """The rotation q [4] (wxyz, w >= 0) as a rotation vector [3]: axis times angle (rad)."""
    angle = 2 * math.acos(min(1.0, float(q[0])))
    return q[1:] / q[1:].norm() * angle if angle > 0 else torch.zeros_like(q[1:])


def _rotvec_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """A rotation vector [3] (axis times angle, rad) as a quaternion [4] (wxyz)."""
    angle = float(rotvec.norm())
    axis = rotvec / angle if angle > 0 else rotvec
    return torch.cat([rotvec.new_tensor([math.cos(angle / 2)]), axis * math.sin(angle / 2)])


def _clamp_turn(q: torch.Tensor, budget: float) -> tuple[torch.Tensor, float]:
    """The rotation q [4] (wxyz, w >= 0) shortened about its own axis to at most ``budget`` rad,
    and the budget left after it."""
    rotvec = _quat_to_rotvec(q)
    angle = float(rotvec.norm())
    if angle <= budget:
        return q, budget - angle
    return _rotvec_to_quat(rotvec * (budget / angle)), 0.0


def _apply_twists(twists: dict[int, tuple[torch.Tensor, torch.Tensor]], labels: torch.Tensor, means: torch.Tensor,
                  quats: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``means`` [N, 3] / ``quats`` [N, 4] (wxyz) of the ids (``labels`` [N]) in ``twists``
    (:meth:`WorldModel.track_twists`) moved ``dt`` s at their twists: turned about the id's
    centroid by angular velocity x dt, and carried by its centroid's velocity x dt."""
    means, quats = means.clone(), quats.clone()
    for label, (omega, velocity) in twists.items():
        mine = labels == label
        q = _rotvec_to_quat(omega * dt).to(means)
        centre = means[mine].mean(0)
        means[mine] = (means[mine] - centre) @ quat_wxyz_to_matrix(q).T + centre + velocity.to(means) * dt
        quats[mine] = quat_multiply(q.expand(int(mine.sum()), 4), quats[mine])
    return means, quats


class Forecast(NamedTuple):
    """The Gaussians' pose at ``time`` (s): ``means`` [N, 3] (m) and ``quats`` [N, 4] wxyz."""

    time: float
    means: torch.Tensor
    quats: torch.Tensor


@dataclass
class UpdateReport:
    """One update: its first and last loss, its time (ms), whether it was rolled back and why,
    the segmentation ids whose codes had collapsed onto the static slot and were recovered after
    it, and those moved back onto their points without a collapse (:meth:`WorldModel.recover_lost`)."""

    time: float
    first_loss: float
    last_loss: float
    ms: float
    rolled_back: bool = False
    reason: str | None = None
    collapsed: list[int] = field(default_factory=list)
    relocated: list[int] = field(default_factory=list)


class WorldModel:
    """The online world model; see the module docstring for the API and the algorithm."""

    def __init__(self, config: WorldModelConfig | None = None, device: str | torch.device | None = None):
        self.config = cfg = config or WorldModelConfig()
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if cfg.forecast_velocity not in FORECAST_VELOCITIES:
            raise ValueError(f"unknown forecast_velocity {cfg.forecast_velocity!r}; allowed: {', '.join(FORECAST_VELOCITIES)}")
        if cfg.densify_to < cfg.num_gaussians:
            raise ValueError(f"densify_to={cfg.densify_to} is below num_gaussians={cfg.num_gaussians}")
        self.generator = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.field = self._fresh_field()
        self.gaussians: Gaussians | None = None
        self.point_offsets: dict[int, torch.Tensor] = {}  # id -> [3] m, with offset_points (seen_points)
        self.label_codes: LabelCodes | None = None  # made with the canonical Gaussians
        self.history: list[Forecast] = []  # the committed states of the last velocity_window frames, oldest first
        self.canonical_means: torch.Tensor | None = None  # g_0 [N, 3], the input of f_vel
        self.time = 0.0
        self.rollbacks = 0
        self.collapses = 0  # labels recovered from a collapse onto the static slot, over all updates
        self.relocations = 0  # labels moved back onto their points without a collapse, over all updates
        self._advance = self._advance_eager
        if cfg.compile:
            mode = "reduce-overhead" if self.device.type == "cuda" else "default"
            self._advance = torch.compile(self._advance_eager, mode=mode, dynamic=False)

    @torch.no_grad()
    def _fresh_field(self) -> VelocityField:
        """A new ``f_vel``, started near rest: the static slot holds most of every code, the
        dynamic slots' velocities are small, but neither is zero, so both get gradients."""
        cfg = self.config
        fresh = VelocityField(cfg.velocity).to(self.device)
        if cfg.velocity.static_slot:
            fresh.code_head[-1].bias[-1] += cfg.static_slot_bias
        fresh.weight_mlp[-1].weight.mul_(cfg.velocity_init_gain)
        fresh.weight_mlp[-1].bias.mul_(cfg.velocity_init_gain)
        return fresh

    # ---- frames ---------------------------------------------------------------------------
    def prepare(self, frame: RGBDFrame | dict) -> RGBDFrame:
        """The frame at the model's resolution (``image_size``), on the model's device. ``frame``
        is an :class:`RGBDFrame` or, as the closed loop gives it, ManiSkill's
        ``obs_mode="pointcloud"`` observation dict of one env (env 0 of the batch)."""
        return resample(_as_frame(frame), self.config.image_size).to(self.device)

    def seen_points(self, frame: RGBDFrame | dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The frame's back-projected points (world [M, 3] m, colours [M, 3], ids [M]; on the CPU)
        that the point term and the ICP take: at the frame's own resolution with
        ``native_points``, else at the model's ``image_size``, whose few pixels of a small target
        (about 12 of Place Cup's branch at 64 px) leave its fit a few mm off. With ``offset_points``,
        once the canonical stage has measured them (:meth:`_point_offsets`), each id's points are
        moved back by its offset, turned with the body (:meth:`_offsets_now`), so that the point
        term and the ICP hold each body's Gaussians where the photometric fit put them against its
        points, instead of taking that offset out as if it were a motion."""
        frame = _as_frame(frame)
        points, colours, labels = (frame if self.config.native_points else resample(frame, self.config.image_size)).to("cpu").backproject()
        if self.point_offsets:
            table = torch.zeros(max(int(labels.max()) if len(labels) else 0, max(self.point_offsets)) + 1, 3)
            for label, offset in self._offsets_now().items():
                table[label] = offset
            points = points - table[labels]
        return points, colours, labels

    @torch.no_grad()
    def _offsets_now(self) -> dict[int, torch.Tensor]:
        """Each id's points offset (:attr:`point_offsets`, measured in the world frame at the
        canonical frame) turned by the rotation [3, 3] that best carries the id's canonical
        Gaussians onto its present ones (:func:`rigid_fit`): the offset sits in the body, so a
        body that has turned since (Place Cup's branch, by 1.3 rad in 3 s) carries it round."""
        means, canonical, labels = self.gaussians.means.detach().cpu(), self.canonical_means.cpu(), self.gaussians.labels.cpu()
        return {label: quat_wxyz_to_matrix(rigid_fit(canonical[labels == label], means[labels == label])[0]) @ offset
                for label, offset in self.point_offsets.items()}

    # ---- canonical stage ------------------------------------------------------------------
    def fit_canonical(self, frame: RGBDFrame | dict, known_poses: dict[int, torch.Tensor] | None = None) -> float:
        """Fit the canonical Gaussians to the frame (or point-cloud observation, :meth:`prepare`)
        at t = 0; returns the final loss. ``known_poses`` (with ``known_poses=True`` in the config):
        see :meth:`update`. With ``register_canonical``, the fitted Gaussians of each id are then
        moved by the ICP (:meth:`_icp`) onto the frame's points of it (:meth:`seen_points`): the
        photometric fit leaves a small body's Gaussians a few mm off its points, and every later
        ICP would take that offset out as if the body had moved."""
        cfg = self.config
        raw = _as_frame(frame)
        frame = self.prepare(raw)
        self._check_known(known_poses)
        drawn_from = raw if cfg.native_init else frame
        self.gaussians = Gaussians.from_frame(drawn_from.to("cpu"), cfg.num_gaussians, generator=self.generator,
                                              init_scale=cfg.init_scale, min_per_label=cfg.min_per_label).to(self.device)
        self.viewmats, self.Ks = frame.viewmats, frame.Ks
        self.width, self.height = frame.size
        optimizer = self._property_optimizer()
        grad_accum = torch.zeros(len(self.gaussians), device=self.device)
        loss = torch.tensor(math.nan)
        for it in range(cfg.canonical_iters):
            views = torch.randperm(len(frame.viewmats), generator=self.generator)[:cfg.canonical_views]
            loss = self._loss(frame, views)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if it < cfg.densify_at:
                grad_accum += self.gaussians.means.grad.norm(dim=-1)
            if it + 1 == cfg.densify_at and cfg.densify_to > len(self.gaussians):
                self._split(grad_accum, cfg.densify_to - len(self.gaussians))
                optimizer = self._property_optimizer()
        if len(self.gaussians) < cfg.densify_to:  # densify_at at or past the last iteration
            self._split(grad_accum, cfg.densify_to - len(self.gaussians))
        self.point_offsets = {}  # none yet: the ICPs below take the raw points
        seen = self.seen_points(raw) if cfg.register_canonical or cfg.offset_points else None
        if cfg.register_canonical:
            labels = self.gaussians.labels
            means, quats = self._icp(seen, {label: labels == label for label in labels.unique().tolist()})
            with torch.no_grad():
                self.gaussians.means.copy_(means)
                self.gaussians.quats.copy_(quats)
        if cfg.offset_points:
            self.point_offsets = self._point_offsets(seen)
        self.canonical_means = self.gaussians.means.detach().clone()
        self.neighbours = (rigidity_neighbours(self.canonical_means, self.gaussians.labels, cfg.rigidity_neighbours)
                           if cfg.lambda_rigidity > 0 else None)
        self.time = 0.0
        self.known_ids = (torch.tensor(sorted(known_poses), dtype=self.gaussians.labels.dtype, device=self.device)
                          if known_poses else torch.zeros(0, dtype=self.gaussians.labels.dtype, device=self.device))
        self.known = torch.isin(self.gaussians.labels, self.known_ids)  # [N] Gaussians that follow known poses
        self.known_body = torch.searchsorted(self.known_ids, self.gaussians.labels[self.known])  # their rows of known_ids
        self.known_body_poses = self._pose_table(known_poses)
        self.history = [self.current()]
        self._pose_optimizer = torch.optim.Adam(
            [self.gaussians.means, self.gaussians.quats], lr=cfg.lr_pose_in_velocity_stage)
        code_params = [*self.field.code_in.parameters(), *self.field.code_hidden.parameters(),
                       *self.field.code_out.parameters(), *self.field.code_head.parameters()]
        self.label_codes = (LabelCodes(self.gaussians.labels, self.field.config.num_codes + int(self.field.config.static_slot))
                            if cfg.label_codes else None)
        self._velocity_optimizer = torch.optim.Adam([
            {"params": code_params, "lr": cfg.lr_velocity * cfg.code_lr_ratio},
            {"params": self.field.weight_mlp.parameters(), "lr": cfg.lr_velocity},
            *([{"params": self.label_codes.parameters(), "lr": cfg.lr_label_codes}] if self.label_codes else []),
        ])
        self._refine_optimizer = self._property_optimizer()
        return float(loss.detach())

    def _split(self, grad_accum: torch.Tensor, count: int) -> None:
        """3DGS-style split of the ``count`` Gaussians with the largest accumulated position
        gradient: each is replaced by two, sampled from it, with scales divided by 1.6."""
        g = self.gaussians
        idx = torch.topk(grad_accum, count).indices
        with torch.no_grad():
            offsets = torch.randn((2, count, 3), generator=self.generator).to(self.device) * g.scales[idx]
            means = g.means.detach().clone()
            means[idx] = g.means[idx] + offsets[0]
            log_scales = g.log_scales.detach().clone()
            log_scales[idx] -= math.log(1.6)
            self.gaussians = Gaussians(
                torch.cat([means, g.means[idx] + offsets[1]]),
                torch.cat([log_scales, log_scales[idx]]),
                torch.cat([g.quats.detach(), g.quats[idx].detach()]),
                torch.cat([g.opacity_logits.detach(), g.opacity_logits[idx].detach()]),
                torch.cat([g.colors.detach(), g.colors[idx].detach()]),
                torch.cat([g.labels, g.labels[idx]]),
            )

    def _property_optimizer(self) -> torch.optim.Optimizer:
        cfg, g = self.config, self.gaussians
        return torch.optim.Adam([
            {"params": [g.means], "lr": cfg.lr_means},
            {"params": [g.log_scales], "lr": cfg.lr_log_scales},
            {"params": [g.quats], "lr": cfg.lr_quats},
            {"params": [g.opacity_logits], "lr": cfg.lr_opacity},
            {"params": [g.colors], "lr": cfg.lr_colors},
        ])

    def _loss(self, frame: RGBDFrame, views: torch.Tensor, means=None, quats=None) -> torch.Tensor:
        width, height = frame.size
        out = render(self.gaussians, frame.viewmats[views], frame.Ks[views], width, height, means=means, quats=quats,
                     backend=self.config.rasterizer)
        return render_loss(out.rgb, out.depth, frame.rgb[views], frame.depth[views],
                           lambda_ssim=self.config.lambda_ssim, depth_scale=self.config.depth_scale)

    # ---- online stage ---------------------------------------------------------------------
    def _integrate(self, means, quats, t0: float, t1: float, codes: torch.Tensor | None = None):
        """Carry Gaussians from t0 to t1 (s) through f_vel, with the slot weights ``codes``
        (default: :meth:`codes`; an iteration that integrates several times computes them once).
        The times enter as 0-d tensors and the step count as a constant, so a compiled
        ``_advance`` is reused across frames."""
        times = torch.tensor([t0, t1], dtype=means.dtype, device=self.device)
        codes = self.codes() if codes is None else codes
        return self._advance(codes, means, quats, times[0], times[1], self._steps(t0, t1))

    def _steps(self, t0: float, t1: float) -> int:
        return max(1, round(self.config.integration_steps * abs(t1 - t0) / self.config.frame_dt))

    def _advance_eager(self, codes, means, quats, t0: torch.Tensor, t1: torch.Tensor, steps: int):
        return integrate(lambda t: self.field.from_codes(codes, t), means, quats, t0, t1, steps)

    def codes(self) -> torch.Tensor:
        """[N, K (+ 1)] every Gaussian's slot weights of ``f_vel`` (last slot static)."""
        return self.field.codes(self.canonical_means, None if self.label_codes is None else self.label_codes())

    def _stateful(self) -> list:
        """Everything an update changes that has a ``state_dict``: restored on rollback."""
        return [self.gaussians, self.field, *([self.label_codes] if self.label_codes else []),
                self._pose_optimizer, self._velocity_optimizer, self._refine_optimizer]

    def update(self, frame: RGBDFrame | dict, t: float, known_poses: dict[int, torch.Tensor] | None = None) -> UpdateReport:
        """Algorithm 1 for the frame (or point-cloud observation, :meth:`prepare`) observed at
        time ``t`` (s, > the model's time).

        ``known_poses`` (required with ``known_poses=True`` in the config, refused without):
        segmentation id -> world pose [7] (``p xyz`` m, ``q wxyz``) at ``t`` of bodies whose motion
        is known, in a robot's case its links (``env.unwrapped.agent.robot.links``; their poses come
        from forward kinematics of ``qpos``). The Gaussians of those ids are carried rigidly by
        each body's pose change instead of through ``f_vel``, which then learns only the rest of
        the scene's motion; forecasts hold them where they are (what the robot will do is the
        policy's to say)."""
        if self.gaussians is None:
            raise RuntimeError("fit_canonical(frame) must run before update()")
        if not t > self.time:
            raise ValueError(f"update time t={t} must be later than the model's time {self.time}")
        self._check_known(known_poses)
        next_poses = self._pose_table(known_poses)
        start = time.perf_counter()
        frame = _as_frame(frame)
        seen = self.seen_points(frame)  # once: the point term's sample and the checks after the update
        frame = self.prepare(frame)
        snapshot = copy.deepcopy([obj.state_dict() for obj in self._stateful()]), self.time
        losses: list[float] = []
        before = self.gaussians.means.detach().clone()
        reason = self._optimise(frame, t, losses, self._carry_known(next_poses), seen)
        jump = float(torch.linalg.norm(self.gaussians.means.detach() - before, dim=-1).max())
        if reason is None and jump > self.config.max_speed * (t - self.time):
            reason = f"a Gaussian moved {jump:.3g} m in {t - self.time:.3g} s, over max_speed={self.config.max_speed:g} m/s"
        params = [p for obj in self._stateful() if isinstance(obj, torch.nn.Module) for p in obj.parameters()]
        if reason is None and not all(bool(torch.isfinite(p).all()) for p in params):
            reason = "non-finite parameters after the update"
        ms = 1000 * (time.perf_counter() - start)
        first, last = (losses[0], losses[-1]) if losses else (math.nan, math.nan)
        if reason is not None:
            for obj, state in zip(self._stateful(), snapshot[0]):
                obj.load_state_dict(state)
            self.time = snapshot[1]
            self.rollbacks += 1
            log.warning("world model update at t=%.3f s rolled back: %s", t, reason)
            return UpdateReport(t, first, last, ms, rolled_back=True, reason=reason)
        self._commit(frame, t)
        self.known_body_poses = next_poses
        collapsed, relocated = self.recover_lost(seen)
        return UpdateReport(t, first, last, 1000 * (time.perf_counter() - start), collapsed=collapsed, relocated=relocated)

    # ---- bodies of known motion ------------------------------------------------------------
    def _check_known(self, known_poses) -> None:
        if self.config.known_poses and not known_poses:
            raise ValueError("known_poses=True in the config: fit_canonical/update need known_poses "
                             "{segmentation id: pose [7]}, e.g. of env.unwrapped.agent.robot.links")
        if not self.config.known_poses and known_poses:
            raise ValueError("known_poses were given but the config has known_poses=False; allowed: set it True")

    def _pose_table(self, known_poses) -> torch.Tensor:
        """[len(known_ids), 7] the pose of each body in :attr:`known_ids` (rows in its order)."""
        if not known_poses:
            return torch.zeros(0, 7, device=self.device)
        missing = sorted(set(self.known_ids.tolist()) - set(known_poses))
        if missing:
            raise ValueError(f"known_poses lack segmentation ids {missing}; given: {sorted(known_poses)}")
        return torch.stack([torch.as_tensor(known_poses[i], dtype=torch.float32) for i in self.known_ids.tolist()]).to(self.device)

    @torch.no_grad()
    def _carry_known(self, next_poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The Gaussians of :attr:`known` (means [n, 3], quats [n, 4] wxyz), carried rigidly from
        where they are by their bodies' pose change from :attr:`known_body_poses` to
        ``next_poses``: x' = R' R^T (x - p) + p', q' = (q_b' q_b^-1) q. None if there are none."""
        if not bool(self.known.any()):
            return None
        then, now = self.known_body_poses[self.known_body], next_poses[self.known_body]
        R = quat_wxyz_to_matrix(now[:, 3:]) @ quat_wxyz_to_matrix(then[:, 3:]).transpose(-1, -2)
        g = self.gaussians
        carried = torch.einsum("nij,nj->ni", R, g.means[self.known] - then[:, :3]) + now[:, :3]
        inverse = then[:, 3:] * torch.tensor([1.0, -1.0, -1.0, -1.0], device=self.device)
        return carried, quat_multiply(quat_multiply(now[:, 3:], inverse), g.quats[self.known])

    def _with_known(self, means: torch.Tensor, quats: torch.Tensor, carried) -> tuple[torch.Tensor, torch.Tensor]:
        """``means``/``quats`` [N, 3 / 4] with the rows of :attr:`known` replaced by ``carried``
        (:meth:`_carry_known`; placed by their poses, not optimised through f_vel)."""
        if carried is None:
            return means, quats
        rows = self.known.nonzero()[:, 0]
        return means.index_put((rows,), carried[0].to(means)), quats.index_put((rows,), carried[1].to(quats))

    def _commit(self, frame: RGBDFrame, t: float) -> None:
        """A successful update with the (prepared) ``frame`` at ``t`` becomes the model's present."""
        self.time = t
        self.history = [*self.history, self.current()][-(self.config.velocity_window + 1):]

    def _step(self, loss: torch.Tensor, optimizers: list, losses: list[float]) -> str | None:
        """One optimiser step on ``loss``, unless it diverged: then the reason, and no step."""
        value = float(loss.detach())
        if not math.isfinite(value):
            return f"non-finite loss {value}"
        if losses and value > self.config.divergence_factor * losses[0]:
            return f"loss {value:.4g} exceeds {self.config.divergence_factor:g}x the update's first loss {losses[0]:.4g}"
        losses.append(value)
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        for opt in optimizers:
            opt.step()
        return None

    def _optimise(self, frame: RGBDFrame, t: float, losses: list[float], carried, seen) -> str | None:
        """T iterations on f_vel and the pose at t' through the integration t' -> t, the move
        to t, then T' iterations on every Gaussian property with f_vel frozen; the Gaussians of
        known poses are placed at ``carried`` (:meth:`_carry_known`) throughout."""
        cfg, g = self.config, self.gaussians
        views = torch.arange(len(frame.viewmats), device=self.device)
        observed = self._observed_points(seen) if cfg.lambda_points > 0 else None
        for it in range(cfg.velocity_iters):
            codes = self.codes()
            means, quats = self._with_known(*self._integrate(g.means, g.quats, self.time, t, codes), carried)
            loss = self._loss(frame, self._views(views, it), means, quats) + self._geometry_loss(means, observed, codes)
            if reason := self._step(loss, [self._velocity_optimizer, self._pose_optimizer], losses):
                return reason
        with torch.no_grad():
            means, quats = self._with_known(*self._integrate(g.means, g.quats, self.time, t), carried)
            g.means.copy_(means)
            g.quats.copy_(quats)
        for it in range(cfg.refine_iters):
            loss = self._loss(frame, self._views(views, cfg.velocity_iters + it))
            if reason := self._step(loss, [self._refine_optimizer], losses):
                return reason
        return None

    @torch.no_grad()
    def _point_offsets(self, seen) -> dict[int, torch.Tensor]:
        """Per segmentation id seen in the canonical frame's points ``seen``, the mean move [3]
        (world frame, m) of its canonical Gaussians under the ICP onto those points
        (:meth:`_icp`): where the photometric fit put a body's Gaussian centres against its
        visible surface (a few mm inside it, or off it on a thin body)."""
        labels = self.gaussians.labels
        mine = {label: labels == label for label in seen[2].unique().tolist() if bool((labels == label).any())}
        means, _ = self._icp(seen, mine)
        return {label: (means[m] - self.gaussians.means[m]).mean(0).detach().cpu() for label, m in mine.items()}

    def _observed_points(self, seen) -> tuple[torch.Tensor, torch.Tensor]:
        """Up to ``points_per_iter`` of the frame's back-projected points (``seen``) [M, 3] and their ids [M]."""
        points, _, labels = seen
        pick = torch.randperm(len(points), generator=self.generator)[:self.config.points_per_iter]
        return points[pick.to(points.device)], labels[pick.to(labels.device)]

    def _geometry_loss(self, means: torch.Tensor, observed, codes: torch.Tensor) -> torch.Tensor | float:
        """The weighted point, rigidity and history terms of the velocity stage (0.0 where all
        are off); ``codes`` are the iteration's slot weights."""
        cfg, loss = self.config, 0.0
        if observed is not None:
            loss = loss + cfg.lambda_points * point_loss(means, self.gaussians.labels, *observed)
        if self.neighbours is not None:
            loss = loss + cfg.lambda_rigidity * rigidity_loss(means, self.canonical_means, self.neighbours)
        if cfg.velocity_window > 0 and len(self.history) > 1:
            loss = loss + cfg.lambda_history * self._history_loss(codes)
        return loss

    def _history_loss(self, codes: torch.Tensor) -> torch.Tensor:
        """Mean distance (m) between each committed state of :attr:`history` and the oldest one
        carried to its time through ``f_vel``: f_vel must reproduce the model's own recent track,
        not only the last frame interval, so that its present velocity is not one interval's."""
        means, quats, loss = self.history[0].means, self.history[0].quats, 0.0
        for before, after in zip(self.history, self.history[1:]):
            means, quats = self._integrate(means, quats, before.time, after.time, codes)
            loss = loss + torch.linalg.norm(means - after.means, dim=-1)[~self.known].mean()
        return loss / (len(self.history) - 1)

    # ---- Gaussians off what is seen of their body ------------------------------------------
    @torch.no_grad()
    def label_matches(self, seen, means: torch.Tensor | None = None) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
        """Per segmentation id of the Gaussians, over the frame's points of that id (``seen``:
        :meth:`seen_points`): the rows [m] of ``means`` [N, 3] (default: the current ones) of
        the nearest Gaussian of that id to each point, and the points [m, 3] (on the CPU), each
        pulled to within 5 cm of its Gaussian, so that a few stray points cannot drag a body."""
        points, _, labels = seen
        means = (self.gaussians.means.detach() if means is None else means).cpu()
        own = self.gaussians.labels
        keep = torch.isin(labels, own.cpu())
        points, labels = points[keep], labels[keep]
        if len(points) == 0:
            return {}
        rows = nearest_same_label(points, labels, means, own.cpu()).cpu()
        offset = points - means[rows]
        norm = torch.linalg.norm(offset, dim=-1, keepdim=True)
        targets = means[rows] + offset * (0.05 / norm.clamp_min(0.05))
        return {label: (rows[labels == label], targets[labels == label]) for label in labels.unique().tolist()}

    def on_static_slot(self, labels) -> set[int]:
        """Of the ids ``labels``, those whose Gaussians sit on the static slot (mean weight over
        ``collapse_static``): with :class:`LabelCodes`, the id's own Gaussians; without, every
        Gaussian, since f_code can then only collapse and recover as a whole. None of them with a
        field that has no static slot."""
        cfg = self.config
        if not self.field.config.static_slot:
            return set()
        static = self.codes().detach()[:, -1]
        if self.label_codes is None:
            return set(labels) if float(static.mean()) > cfg.collapse_static else set()
        return {label for label in labels if float(static[self.gaussians.labels == label].mean()) > cfg.collapse_static}

    @torch.no_grad()
    def recover_lost(self, seen) -> tuple[list[int], list[int]]:
        """After an update, with the frame's back-projected points ``seen``: the ids (other than
        those of known poses) whose Gaussians have lost what is seen of them, each moved back
        onto its points by the ICP (:meth:`_icp`). Returns two lists:

        - collapsed: ids on the static slot (:meth:`on_static_slot`) whose Gaussians the steps
          move more than ``collapse_error`` in the mean. Their code logits are also set back to
          their initial pattern (with :class:`LabelCodes`, the id's row; without, the whole of
          ``f_code`` is re-initialised); ``collapses`` counts them;
        - relocated (with ``relocate_error`` > 0): ids not on the static slot whose Gaussians the
          steps move more than ``relocate_error`` in the mean; ``relocations`` counts them.

        After either, the committed present becomes the moved state, so that the track over the
        history has the catch-up in it, and f_vel is refitted to that track
        (:meth:`_fit_history`). The history is kept: emptying it would take every other id's
        track forecast away for the next updates (a robot link collapses a few times in a Place
        Cup episode). An id on the static slot is never relocated: if it has
        moved, that is a collapse, which relocation would hide, and if it has not, its shift is
        the nearest-point offsets' bias where the view of it changes.

        Both take the whole ICP's move, since one step underestimates a motion: most of a body's
        points still lie near some of its Gaussians. The other ids are left where they were."""
        cfg, g = self.config, self.gaussians
        known = set(self.known_ids.tolist())
        matches = {label: m for label, m in self.label_matches(seen).items() if label not in known}
        static = self.on_static_slot(matches)
        moving = [label for label in matches if label in static or cfg.relocate_error > 0]
        if not moving:
            return [], []
        mine = {label: g.labels == label for label in moving}
        means, quats = self._icp(seen, mine, matches)
        moved = {label: float(torch.linalg.norm(means[m] - g.means[m], dim=-1).mean()) for label, m in mine.items()}
        collapsed = [label for label in moving if label in static and moved[label] > cfg.collapse_error]
        relocated = [label for label in moving if label not in static and moved[label] > cfg.relocate_error]
        for label in collapsed + relocated:
            g.means[mine[label]] = means[mine[label]]
            g.quats[mine[label]] = quats[mine[label]]
        if collapsed and self.label_codes is None:
            self._reinit_code_net()
        elif collapsed:
            self._reset_label_codes(collapsed)
        if collapsed:
            log.warning("world model at t=%.3f s: ids %s had collapsed onto the static slot; recovered", self.time, collapsed)
        if collapsed or relocated:
            self.history[-1] = self.current()
            self._fit_history()
        self.collapses += len(collapsed)
        self.relocations += len(relocated)
        return collapsed, relocated

    @torch.no_grad()
    def _icp(self, seen, mine: dict[int, torch.Tensor], matches=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``relocate_steps`` ICP steps of each id's Gaussians (``mine``: id -> [N] bool mask)
        onto the frame's points of it (``seen``; ``matches``: its :meth:`label_matches` for the
        current Gaussians, if already made): each step matches every point to the id's nearest
        Gaussian and applies the rigid motion (:func:`rigid_fit`; with ``relocate_rotation=False``
        its translation alone, the mean offset) that carries the matched Gaussians onto their
        points. Returns all the Gaussians' moved means [N, 3] and quats [N, 4] (wxyz); the
        Gaussians themselves are left as they are."""
        cfg, g = self.config, self.gaussians
        means, quats = g.means.detach().clone(), g.quats.detach().clone()
        budget = dict.fromkeys(mine, cfg.max_spin * cfg.frame_dt)  # rad each id may still turn
        for step in range(cfg.relocate_steps):
            matches = matches if step == 0 and matches is not None else self.label_matches(seen, means)
            on_cpu = means.cpu()  # the ids' rows are disjoint, so one copy serves the whole step
            for label, rows_of_label in mine.items():
                if label not in matches:
                    continue
                rows, targets = matches[label]
                matched = on_cpu[rows]
                q = rigid_fit(matched, targets)[0] if cfg.relocate_rotation else torch.tensor([1.0, 0.0, 0.0, 0.0])
                q, budget[label] = _clamp_turn(q, budget[label])
                t = targets.mean(0) - quat_wxyz_to_matrix(q) @ matched.mean(0)
                q, t = q.to(means), t.to(means)
                means[rows_of_label] = means[rows_of_label] @ quat_wxyz_to_matrix(q).T + t
                quats[rows_of_label] = quat_multiply(q.expand(int(rows_of_label.sum()), 4), quats[rows_of_label])
        return means, quats

    @torch.enable_grad()
    def _fit_history(self) -> None:
        """``velocity_iters`` steps of f_vel on the history term alone (no rendering), so that the
        velocity it holds now is that of the track with the relocation's catch-up in it."""
        if self.config.velocity_window == 0 or len(self.history) < 2:
            return
        for _ in range(self.config.velocity_iters):
            loss = self._history_loss(self.codes())
            self._velocity_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._velocity_optimizer.step()

    def _reset_label_codes(self, labels: list[int]) -> None:
        """Give each id's Gaussians the mean code logits of a fresh field (zeros and the static
        bias), whatever f_code now says for them; its optimiser moments are cleared."""
        param = self.label_codes.logits
        raw = self.field.codes_logits(self.canonical_means)
        fresh = torch.zeros(raw.shape[-1], device=self.device)
        fresh[-1] = self.config.static_slot_bias
        state = self._velocity_optimizer.state.get(param, {})
        for label in labels:
            row = self.label_codes.index[self.gaussians.labels == label][0]
            param[row] = fresh - raw[self.gaussians.labels == label].mean(0)
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    state[key][row] = 0.0

    def _reinit_code_net(self) -> None:
        """A fresh ``f_code`` (the initialisation of ``__init__``), with fresh optimiser moments."""
        fresh = self._fresh_field()
        for name in ("code_in", "code_hidden", "code_out", "code_head"):
            getattr(self.field, name).load_state_dict(getattr(fresh, name).state_dict())
            for p in getattr(self.field, name).parameters():
                self._velocity_optimizer.state.pop(p, None)

    def _views(self, views: torch.Tensor, it: int) -> torch.Tensor:
        """The ``update_views`` cameras of iteration ``it``, cycling through all of them."""
        n = self.config.update_views
        return views[(torch.arange(n) + it * n) % len(views)].unique()

    # ---- outputs --------------------------------------------------------------------------
    @torch.no_grad()
    def velocity_components(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current positions [N, 3] (m) and basic velocity components V_t [N, 6]
        ([v_x, v_y, v_z, w_z, w_y, w_x], m/s and rad/s); zero for the Gaussians of known poses,
        whose motion the model does not forecast."""
        components = self.field.from_codes(self.codes(), self.time)
        return self.gaussians.means.detach().clone(), components.masked_fill(self.known[:, None], 0.0)

    @torch.no_grad()
    def current(self) -> Forecast:
        return Forecast(self.time, self.gaussians.means.detach().clone(), self.gaussians.quats.detach().clone())

    @torch.no_grad()
    def predict(self, horizon_steps: int, dt: float | None = None, velocity: str | None = None) -> list[Forecast]:
        """The Gaussians 1 ... ``horizon_steps`` intervals of ``dt`` (default ``frame_dt``) ahead,
        by ``velocity`` (default ``forecast_velocity``): integrated through ``f_vel`` at the
        future times (``"field"``), through its components at the present time held constant
        (``"held"``), or each id moved at the constant rigid velocity of its own recent track
        (``"track"``, :meth:`track_twists`); the Gaussians of known poses are held where they are."""
        dt = self.config.frame_dt if dt is None else dt
        mode = self.config.forecast_velocity if velocity is None else velocity
        if mode not in FORECAST_VELOCITIES:
            raise ValueError(f"unknown forecast velocity {mode!r}; allowed: {', '.join(FORECAST_VELOCITIES)}")
        state = self.current()
        held = self.field.from_codes(self.codes(), self.time) if mode == "held" else None
        twists = self.track_twists() if mode == "track" else None
        out = []
        for _ in range(horizon_steps):
            if mode == "track":
                means, quats = _apply_twists(twists, self.gaussians.labels, state.means, state.quats, dt)
            elif mode == "held":
                means, quats = integrate(lambda t: held, state.means, state.quats, state.time, state.time + dt,
                                         self._steps(state.time, state.time + dt))
            else:
                means, quats = self._integrate(state.means, state.quats, state.time, state.time + dt)
            known = self.known[:, None]
            state = Forecast(state.time + dt, torch.where(known, state.means, means), torch.where(known, state.quats, quats))
            out.append(state)
        return out

    @torch.no_grad()
    def track_twists(self) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
        """Per segmentation id, the constant rigid velocity that carries its Gaussians from the
        oldest committed state of :attr:`history` to the newest (:func:`rigid_fit` of one onto the
        other, over the time between them): (angular velocity [3] rad/s, world-frame rotation
        vector per second, about the id's centroid; the centroid's velocity [3] m/s). Empty while
        the history holds one state."""
        first, last = self.history[0], self.history[-1]
        span = last.time - first.time
        if span <= 0:
            return {}
        twists = {}
        for label in self.gaussians.labels.unique().tolist():
            mine = self.gaussians.labels == label
            before, after = first.means[mine].cpu(), last.means[mine].cpu()
            twists[label] = (_quat_to_rotvec(rigid_fit(before, after)[0]) / span, (after.mean(0) - before.mean(0)) / span)
        return twists

    @torch.no_grad()
    def render(self, state: Forecast | None = None, viewmats=None, Ks=None, width: int | None = None,
               height: int | None = None, colors: torch.Tensor | None = None) -> Render:
        """Render ``state`` (default: the current one) with the given cameras (default: the
        canonical frame's, at the model's resolution)."""
        state = self.current() if state is None else state
        viewmats = self.viewmats if viewmats is None else viewmats
        Ks = self.Ks if Ks is None else Ks
        width = width or self.width
        height = height or self.height
        return render(self.gaussians, viewmats, Ks, width, height, means=state.means, quats=state.quats, colors=colors,
                      backend=self.config.rasterizer)
