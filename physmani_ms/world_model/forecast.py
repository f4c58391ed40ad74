"""What the world model says of the present and the future: the Gaussians' current state, their
velocity components, forecasts, and renders of either.

A stage of :class:`~physmani_ms.world_model.online.WorldModel` (a mixin over its state).
Forecasts move the Gaussians by ``forecast_velocity``: ``"track"`` (ours, the default) moves each
segmentation id at the constant rigid velocity of its own committed track over the history, which
forecast better than ``f_vel`` on every expert stream measured (``docs/world_model.md``);
``"field"`` (the paper) integrates ``f_vel`` at the future times; ``"held"`` integrates its
components at the present time, held constant. The Gaussians of known poses are held, and so are
those the last update held still (``update.hold_still``).

Given the robot's plan (``predict(h, robot=...)``: each link's pose at the present and at each of
the next h frame intervals, e.g. the forward kinematics of the joint targets the executor will
send), the links' Gaussians follow it instead, and so does a body that the model's own track
shows riding on one of the links (:func:`riders`: a grasped cube moves with the hand).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from physmani_ms.rotations import quat_multiply, quat_to_matrix, quat_to_rotvec, rotvec_to_quat
from physmani_ms.world_model.config import FORECAST_VELOCITIES
from physmani_ms.world_model.integrator import integrate
from physmani_ms.world_model.known_bodies import KnownBodies, PoseMap
from physmani_ms.world_model.rasterizer import Render, render
from physmani_ms.world_model.rigid_fit import group_means, rigid_fit, rigid_fits

Twists = dict[int, tuple[torch.Tensor, torch.Tensor]]  # id -> (angular velocity [3] rad/s, velocity [3] m/s)


class Forecast(NamedTuple):
    """The Gaussians' pose at ``time`` (s): ``means`` [N, 3] (m) and ``quats`` [N, 4] wxyz."""

    time: float
    means: torch.Tensor
    quats: torch.Tensor


def track_twists(first: Forecast, last: Forecast, labels: torch.Tensor) -> Twists:
    """Per segmentation id of ``labels`` [N], the constant rigid velocity that carries its
    Gaussians from ``first`` to ``last`` (:func:`rigid_fits` of one onto the other, over the time
    between them): angular velocity [3] (a world-frame rotation vector per second, about the id's
    centroid) and the centroid's velocity [3] (m/s). Empty if no time passed between them."""
    span = last.time - first.time
    if span <= 0:
        return {}
    ids, groups = torch.unique(labels.cpu(), return_inverse=True)
    before, after = first.means.cpu(), last.means.cpu()
    turns, _ = rigid_fits(before, after, groups, len(ids))
    moves = group_means(after, groups, len(ids)) - group_means(before, groups, len(ids))
    return {label: (quat_to_rotvec(q) / span, move / span) for label, q, move in zip(ids.tolist(), turns, moves)}


def riders(history: list[Forecast], labels: torch.Tensor, links: list[int], reach: float = 0.05,
           tolerance: float = 0.01, min_move: float = 0.01) -> dict[int, int]:
    """Of the ids of ``labels`` [N] other than ``links``, those that the committed track
    ``history`` (oldest first) shows riding on one of the links, mapped to that link: over the
    history the id's centroid moved at least ``min_move`` (m), and at every state it lay within
    ``tolerance`` (m) of where the link's own motion from that state to the newest
    (:func:`rigid_fit` of the link's Gaussians) carries it; and one of its Gaussians now lies
    within ``reach`` (m) of one of the link's. Of several such links, the one that carries it best."""
    if len(history) < 2:
        return {}
    labels, states = labels.cpu(), [state.means.cpu() for state in history]
    now = states[-1]
    centres = {label: [means[labels == label].mean(0) for means in states]
               for label in sorted(set(labels.unique().tolist()) - set(links))}
    moved = {label: c for label, c in centres.items() if float((c[-1] - c[0]).norm()) >= min_move}
    found: dict[int, tuple[float, int]] = {}
    for link in links:
        on_link = labels == link
        if not bool(on_link.any()) or not moved:
            continue
        motions = [rigid_fit(means[on_link], now[on_link]) for means in states[:-1]]
        for label, c in moved.items():
            if float(torch.cdist(now[labels == label], now[on_link]).min()) > reach:
                continue
            miss = max(float((quat_to_matrix(q) @ then + t - c[-1]).norm()) for (q, t), then in zip(motions, c))
            if miss <= tolerance and miss < found.get(label, (float("inf"), 0))[0]:
                found[label] = (miss, link)
    return {label: link for label, (_, link) in found.items()}


def apply_twists(twists: Twists, labels: torch.Tensor, means: torch.Tensor, quats: torch.Tensor,
                 dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``means`` [N, 3] / ``quats`` [N, 4] (wxyz) of the ids (``labels`` [N]) in ``twists``
    moved ``dt`` s at their twists: turned about the id's centroid by angular velocity x dt, and
    carried by its centroid's velocity x dt."""
    means, quats = means.clone(), quats.clone()
    for label, (omega, velocity) in twists.items():
        mine = labels == label
        q = rotvec_to_quat(omega * dt).to(means)
        centre = means[mine].mean(0)
        means[mine] = (means[mine] - centre) @ quat_to_matrix(q).T + centre + velocity.to(means) * dt
        quats[mine] = quat_multiply(q.expand(int(mine.sum()), 4), quats[mine])
    return means, quats


class ForecastStage:
    @torch.no_grad()
    def current(self) -> Forecast:
        return Forecast(self.time, self.gaussians.means.detach().clone(), self.gaussians.quats.detach().clone())

    @torch.no_grad()
    def velocity_components(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current positions [N, 3] (m) and basic velocity components V_t [N, 6]
        ([v_x, v_y, v_z, w_z, w_y, w_x], m/s and rad/s); zero for the Gaussians of known poses,
        whose motion the model does not forecast, and for those it holds still (:attr:`held`)."""
        components = self.field.from_codes(self.codes(), self.time)
        return self.gaussians.means.detach().clone(), components.masked_fill(self._unforecast()[:, None], 0.0)

    def _unforecast(self) -> torch.Tensor:
        """[N] bool: the Gaussians whose motion the model does not forecast, of known poses or held
        still by the last update (:attr:`held`)."""
        return self.known.mask | self.held

    @torch.no_grad()
    def track_twists(self) -> Twists:
        """:func:`track_twists` from the oldest committed state of :attr:`history` to the newest."""
        return track_twists(self.history[0], self.history[-1], self.gaussians.labels)

    @torch.no_grad()
    def predict(self, horizon_steps: int, dt: float | None = None, velocity: str | None = None,
                robot: PoseMap | None = None) -> list[Forecast]:
        """The Gaussians 1 ... ``horizon_steps`` intervals of ``dt`` (default ``frame_dt``) ahead,
        by ``velocity`` (default ``forecast_velocity``; see the module docstring). With ``robot``
        (segmentation id of each link -> its world poses [horizon_steps + 1, 7], ``p xyz`` m then
        ``q wxyz``, at the present and at each step ahead), the links' Gaussians and those of the
        bodies riding on them (:func:`riders`) are carried rigidly by the links' planned poses."""
        dt = self.config.frame_dt if dt is None else dt
        plan = self._plan(robot, horizon_steps)
        mode = self.config.forecast_velocity if velocity is None else velocity
        if mode not in FORECAST_VELOCITIES:
            raise ValueError(f"unknown forecast velocity {mode!r}; allowed: {', '.join(FORECAST_VELOCITIES)}")
        state = now = self.current()
        held = self.field.from_codes(self.codes(), self.time) if mode == "held" else None
        twists = self.track_twists() if mode == "track" else None
        known = self._unforecast()[:, None]
        out = []
        for _ in range(horizon_steps):
            if mode == "track":
                means, quats = apply_twists(twists, self.gaussians.labels, state.means, state.quats, dt)
            elif mode == "held":
                means, quats = integrate(lambda t: held, state.means, state.quats, state.time, state.time + dt,
                                         self._steps(state.time, state.time + dt))
            else:
                means, quats = self._integrate(state.means, state.quats, state.time, state.time + dt)
            state = Forecast(state.time + dt, torch.where(known, state.means, means), torch.where(known, state.quats, quats))
            out.append(state)
        if plan is not None:
            bodies, poses = plan
            for k, ahead in enumerate(out):
                carried = bodies.carry(now.means, now.quats, bodies.pose_table({i: p[k + 1] for i, p in poses.items()}))
                out[k] = Forecast(ahead.time, *bodies.place(ahead.means, ahead.quats, carried))
        return out

    def _plan(self, robot: PoseMap | None, horizon_steps: int) -> tuple[KnownBodies, PoseMap] | None:
        """The robot's plan (:meth:`predict`) checked, as the bodies it carries (each rider's
        Gaussians under its link's id, at the link's present pose) and the poses by link."""
        if robot is None:
            return None
        poses = {int(i): torch.as_tensor(p, dtype=torch.float32) for i, p in robot.items()}
        for i, p in poses.items():
            if p.shape != (horizon_steps + 1, 7):
                raise ValueError(f"robot[{i}] has shape {tuple(p.shape)}; allowed: ({horizon_steps + 1}, 7), "
                                 "the link's pose now and at each of the horizon's steps")
        labels = self.gaussians.labels.clone()
        for rider, link in riders(self.history, labels, sorted(poses)).items():
            labels[labels == rider] = link
        return KnownBodies(labels, {i: p[0] for i, p in poses.items()}, self.device), poses

    @torch.no_grad()
    def render(self, state: Forecast | None = None, viewmats=None, Ks=None, width: int | None = None,
               height: int | None = None, colors: torch.Tensor | None = None) -> Render:
        """Render ``state`` (default: the current one) with the given cameras (default: the
        canonical frame's, at the model's resolution)."""
        state = self.current() if state is None else state
        viewmats = self.viewmats if viewmats is None else viewmats
        Ks = self.Ks if Ks is None else Ks
        return render(self.gaussians, viewmats, Ks, width or self.width, height or self.height, means=state.means,
                      quats=state.quats, colors=colors, backend=self.config.rasterizer)
