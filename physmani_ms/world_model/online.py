"""PhysMani's online world model (paper Sec. 3.2, Algorithm 1, Appendix A.1 and A.3).

A streaming API over ManiSkill's ``obs_mode="pointcloud"`` observations, or posed multi-camera
RGB-D frames (:class:`RGBDFrame`) for those who render images only:

    model = WorldModel(world_model_config("small"))
    model.fit_canonical(obs0)              # t = 0: canonical Gaussians, count fixed afterwards
    report = model.update(obs, t)          # advance t' -> t with f_vel, T + T' iterations
    g, V = model.velocity_components()     # positions [N, 3] (m), V_t [N, 6] (m/s, rad/s)
    future = model.predict(10)             # 10 Forecasts, one per frame interval ahead
    future = model.predict(10, robot=plan) # ... with the links (and what they carry) on their planned poses
    view = model.render(future[-1])        # Render of a forecast (or of the current state)

Times are seconds of sim time since the canonical frame; positions are metres in the world frame;
quaternions wxyz. Frames are resampled to the config's ``image_size`` (side, px) before fitting,
so that the model's cameras are the frame's cameras at that resolution (:meth:`WorldModel.prepare`);
the point term and the ICP take the frame's points at its own resolution (``native_points``,
:meth:`WorldModel.seen_points`).

The stages, one module each, over the state that :class:`WorldModel` holds:
- ``canonical.py``: the canonical fit at t = 0 (:meth:`WorldModel.fit_canonical`);
- ``update.py``: Algorithm 1's T + T' iterations;
- ``recovery.py``: collapse recovery and relocation after each update;
- ``forecast.py``: the present, the velocity components, forecasts and renders;
- ``known_bodies.py``: the Gaussians of bodies whose poses the caller gives (a robot's links).

An update whose loss is not finite or diverges, or that moves a Gaussian faster than
``update.max_speed``, rolls the whole model back to its state before the update; the returned
:class:`UpdateReport` says so and ``model.rollbacks`` counts it.

``compile=True`` wraps the fixed-shape part of an iteration (the integration through
``f_weight`` and the basis, given the iteration's ``f_code`` weights, computed once per
iteration) in ``torch.compile``; on CUDA with ``mode="reduce-overhead"``, i.e. CUDA graphs. The
rasteriser's CPU path has data-dependent pair counts and stays eager.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import torch

from physmani_ms.rotations import quat_to_matrix
from physmani_ms.world_model.canonical import CanonicalStage
from physmani_ms.world_model.config import WorldModelConfig
from physmani_ms.world_model.forecast import Forecast, ForecastStage
from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame, as_frame, resample
from physmani_ms.world_model.known_bodies import KnownBodies, PoseMap, check_known_poses
from physmani_ms.world_model.recovery import RecoveryStage
from physmani_ms.world_model.rigid_fit import rigid_fits
from physmani_ms.world_model.still_bodies import StillBodies
from physmani_ms.world_model.update import UpdateStage
from physmani_ms.world_model.velocity_field import LabelCodes, VelocityField

log = logging.getLogger(__name__)


def cloned(state):
    """A copy of a ``state_dict`` (nested dicts, lists and tuples) with every tensor cloned and
    everything else shared: the update's rollback snapshot, about 6x faster than ``copy.deepcopy``."""
    if isinstance(state, torch.Tensor):
        return state.clone()
    if isinstance(state, dict):
        return type(state)((key, cloned(value)) for key, value in state.items())
    if isinstance(state, (list, tuple)):
        return type(state)(cloned(value) for value in state)
    return state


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


class WorldModel(CanonicalStage, UpdateStage, RecoveryStage, ForecastStage):
    """The online world model; see the module docstring for the API and the stages."""

    def __init__(self, config: WorldModelConfig | None = None, device: str | torch.device | None = None):
        self.config = cfg = config or WorldModelConfig()
        cfg.check()
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.generator = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.field = self._fresh_field()
        self.gaussians: Gaussians | None = None
        self.canonical_means: torch.Tensor | None = None  # g_0 [N, 3], the input of f_vel
        self.known: KnownBodies | None = None  # made with the canonical Gaussians
        self.still_bodies: StillBodies | None = None  # with update.hold_still, made with the canonical Gaussians
        self.held: torch.Tensor | None = None  # [N] bool: the Gaussians of the ids the last update held still
        self.held_history: list[torch.Tensor] = []  # held of the update that made each committed state after the oldest
        self.point_offsets: dict[int, torch.Tensor] = {}  # id -> [3] m, with canonical.offset_points (seen_points)
        self.label_codes: LabelCodes | None = None  # made with the canonical Gaussians
        self.history: list[Forecast] = []  # the committed states of the last velocity_window frames, oldest first
        self.time = 0.0
        self.rollbacks = 0
        self.collapses = 0  # ids recovered from a collapse onto the static slot, over all updates
        self.relocations = 0  # ids moved back onto their points without a collapse, over all updates
        self._advance = self._advance_eager
        if cfg.compile:
            mode = "reduce-overhead" if self.device.type == "cuda" else "default"
            self._advance = torch.compile(self._advance_eager, mode=mode, dynamic=False)

    def update(self, frame: RGBDFrame | dict, t: float, known_poses: PoseMap | None = None) -> UpdateReport:
        """Algorithm 1 for the frame (or point-cloud observation, :meth:`prepare`) observed at
        time ``t`` (s, > the model's time).

        ``known_poses`` (required with ``known_poses=True`` in the config, refused without):
        segmentation id -> world pose [7] (``p xyz`` m, ``q wxyz``) at ``t`` of bodies whose motion
        is known, in a robot's case its links (``env.unwrapped.agent.robot.links``; their poses come
        from forward kinematics of ``qpos``). Their Gaussians are carried rigidly by each body's
        pose change instead of through ``f_vel``, which then learns only the rest of the scene's
        motion; forecasts hold them where they are, unless ``predict`` is given the robot's plan.

        With ``update.hold_still``, the ids that the frame shows still (:class:`StillBodies`) are
        held where they are through the update, as known bodies are: their points leave the point
        term and the recovery's ICP, and until the next update forecasts hold them and
        :meth:`velocity_components` gives them no velocity. The history term leaves out every
        Gaussian held in any of its intervals: a body at rest that starts to move would otherwise
        teach ``f_vel`` its rest, and the static slot would take every id."""
        if self.gaussians is None:
            raise RuntimeError("fit_canonical(frame) must run before update()")
        if not t > self.time:
            raise ValueError(f"update time t={t} must be later than the model's time {self.time}")
        check_known_poses(self.config.known_poses, known_poses)
        next_poses = self.known.pose_table(known_poses)
        start = time.perf_counter()
        raw = as_frame(frame).to("cpu")
        still, moving = self.still_bodies.judge(raw) if self.still_bodies is not None else (set(), set())
        seen = self.seen_points(raw, leave_out=still)  # once: the point term's sample and the recovery after the update
        frame = self.prepare(raw)
        snapshot = [cloned(obj.state_dict()) for obj in self._stateful()], self.time
        losses: list[float] = []
        before = self.gaussians.means.detach().clone()
        carried = self.known.carry(self.gaussians.means, self.gaussians.quats, next_poses)
        held = self._held(still)
        reason = self._optimise(frame, t, losses, carried, seen, held) or self._diverged(before, t)
        first, last = (losses[0], losses[-1]) if losses else (math.nan, math.nan)
        if reason is not None:
            for obj, state in zip(self._stateful(), snapshot[0]):
                obj.load_state_dict(state)
            self.time = snapshot[1]
            self.rollbacks += 1
            log.warning("world model update at t=%.3f s rolled back: %s", t, reason)
            return UpdateReport(t, first, last, 1000 * (time.perf_counter() - start), rolled_back=True, reason=reason)
        self._commit(frame, t)
        self.known.poses = next_poses
        if self.still_bodies is not None:
            self.still_bodies.commit(raw, moving)
        collapsed, relocated = self.recover_lost(seen)
        return UpdateReport(t, first, last, 1000 * (time.perf_counter() - start), collapsed=collapsed, relocated=relocated)

    @torch.no_grad()
    def _held(self, still: set[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """Marks the Gaussians of the ``still`` ids as :attr:`held`; returns their rows [n] and
        present means [n, 3] and quats [n, 4], at which the update holds them (None if none)."""
        self.held = torch.isin(self.gaussians.labels, torch.tensor(sorted(still), dtype=self.gaussians.labels.dtype,
                                                                    device=self.device))
        if not still:
            return None
        rows = self.held.nonzero()[:, 0]
        return rows, self.gaussians.means[rows].clone(), self.gaussians.quats[rows].clone()

    def _diverged(self, before: torch.Tensor, t: float) -> str | None:
        """Why the optimised model must be rolled back, judged after the iterations: a Gaussian
        moved faster than ``max_speed`` from ``before`` [N, 3], or a parameter is not finite."""
        max_speed = self.config.update.max_speed
        jump = float(torch.linalg.norm(self.gaussians.means.detach() - before, dim=-1).max())
        if jump > max_speed * (t - self.time):
            return f"a Gaussian moved {jump:.3g} m in {t - self.time:.3g} s, over max_speed={max_speed:g} m/s"
        params = [p for obj in self._stateful() if isinstance(obj, torch.nn.Module) for p in obj.parameters()]
        if not all(bool(torch.isfinite(p).all()) for p in params):
            return "non-finite parameters after the update"
        return None

    def _stateful(self) -> list:
        """Everything an update changes that has a ``state_dict``: restored on rollback."""
        return [self.gaussians, self.field, *([self.label_codes] if self.label_codes else []),
                self._pose_optimizer, self._velocity_optimizer, self._refine_optimizer]

    def _commit(self, frame: RGBDFrame, t: float) -> None:
        """A successful update with the (prepared) ``frame`` at ``t`` becomes the model's present."""
        self.time = t
        self.history = [*self.history, self.current()][-(self.config.update.velocity_window + 1):]
        intervals = len(self.history) - 1
        self.held_history = [*self.held_history, self.held][-intervals:] if intervals else []

    @torch.no_grad()
    def _fresh_field(self) -> VelocityField:
        """A new ``f_vel``, started near rest: the static slot holds most of every code, the
        dynamic slots' velocities are small, but neither is zero, so both get gradients."""
        cfg = self.config
        fresh = VelocityField(cfg.velocity).to(self.device)
        if cfg.velocity.static_slot:
            fresh.code_head[-1].bias[-1] += cfg.update.static_slot_bias
        fresh.weight_mlp[-1].weight.mul_(cfg.update.velocity_init_gain)
        fresh.weight_mlp[-1].bias.mul_(cfg.update.velocity_init_gain)
        return fresh

    # ---- frames ---------------------------------------------------------------------------
    def prepare(self, frame: RGBDFrame | dict) -> RGBDFrame:
        """The frame at the model's resolution (``image_size``), on the model's device. ``frame``
        is an :class:`RGBDFrame` or, as the closed loop gives it, ManiSkill's
        ``obs_mode="pointcloud"`` observation dict of one env (env 0 of the batch)."""
        return resample(as_frame(frame), self.config.image_size).to(self.device)

    def seen_points(self, frame: RGBDFrame | dict, leave_out=()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The frame's back-projected points (world [M, 3] m, colours [M, 3], ids [M]; on the CPU)
        that the point term and the ICP take: at the frame's own resolution with
        ``native_points``, else at the model's ``image_size``, whose few pixels of a small target
        (about 12 of Place Cup's branch at 64 px) leave its fit a few mm off. With
        ``canonical.offset_points``, once the canonical stage has measured them
        (:meth:`_point_offsets`), each id's points are moved back by its offset, turned with the
        body (:meth:`_offsets_now`), so that the point term and the ICP hold each body's Gaussians
        where the photometric fit put them against its points, instead of taking that offset out
        as if it were a motion. The points of the ids ``leave_out`` are left out."""
        frame = as_frame(frame)
        cfg = self.config
        points, colours, labels = (frame if cfg.native_points else resample(frame, cfg.image_size)).to("cpu").backproject()
        if leave_out:
            keep = ~torch.isin(labels, torch.tensor(sorted(leave_out), dtype=labels.dtype))
            points, colours, labels = points[keep], colours[keep], labels[keep]
        if self.point_offsets:  # row id + 1: unsegmented frames' points have id -1
            table = torch.zeros(max(int(labels.max()) if len(labels) else 0, max(self.point_offsets)) + 2, 3)
            for label, offset in self._offsets_now().items():
                table[label + 1] = offset
            points = points - table[labels + 1]
        return points, colours, labels

    @torch.no_grad()
    def _offsets_now(self) -> dict[int, torch.Tensor]:
        """Each id's points offset (:attr:`point_offsets`, measured in the world frame at the
        canonical frame) turned by the rotation [3, 3] that best carries the id's canonical
        Gaussians onto its present ones (:func:`rigid_fits`): the offset sits in the body, so a
        body that has turned since (Place Cup's branch, by 1.3 rad in 3 s) carries it round."""
        means, canonical, labels = self.gaussians.means.detach().cpu(), self.canonical_means.cpu(), self.gaussians.labels.cpu()
        ids = torch.tensor(sorted(self.point_offsets), dtype=labels.dtype)
        rows = torch.isin(labels, ids)
        turns, _ = rigid_fits(canonical[rows], means[rows], torch.searchsorted(ids, labels[rows]), len(ids))
        return {label: quat_to_matrix(q) @ self.point_offsets[label] for label, q in zip(ids.tolist(), turns)}
