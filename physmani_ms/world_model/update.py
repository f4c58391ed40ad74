"""The update of Algorithm 1 (paper Sec. 3.2): the Gaussians at t' carried to t by RK2 through
``f_vel``; T iterations on ``f_vel`` and the pose at t' through that integration; the move to t;
T' iterations on every Gaussian property with ``f_vel`` frozen.

A stage of :class:`~physmani_ms.world_model.online.WorldModel` (a mixin over its state; settings
``config.update``). Ours adds three terms to the velocity stage, each measured alone in
``benchmarks/world_model.py`` (``docs/world_model.md``): the point term (``lambda_points``), the
rigidity term (``lambda_rigidity``) and the history term (``velocity_window``, ``lambda_history``:
``f_vel`` must also carry the oldest committed state of the window through each later one).
An iteration whose loss is not finite, or over ``divergence_factor`` times the update's first,
stops the update with a reason, and the model rolls it back.
"""

from __future__ import annotations

import math

import torch

from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.integrator import integrate, rk2_times
from physmani_ms.world_model.known_bodies import pin
from physmani_ms.world_model.losses import point_loss, rigidity_loss


class UpdateStage:
    def _optimise(self, frame: RGBDFrame, t: float, losses: list[float], carried, seen, held=None) -> str | None:
        """T iterations on f_vel and the pose at t' through the integration t' -> t, the move
        to t, then T' iterations on every Gaussian property with f_vel frozen; the Gaussians of
        known poses are placed at ``carried`` (:meth:`KnownBodies.carry`) throughout, and those of
        still ids at ``held`` (rows, means, quats; :meth:`WorldModel._held`), to which the
        refinement's moves of them are undone. Returns why the update diverged, or None."""
        cfg, g = self.config.update, self.gaussians
        views = torch.arange(len(frame.viewmats), device=self.device)
        observed = self._observed_points(seen) if cfg.lambda_points > 0 else None

        moving = (~self.held).nonzero()[:, 0]  # the rows that f_vel carries; the held ones stay pinned

        def carry(codes):
            """Every Gaussian at t: those of ``moving`` through f_vel (slot weights ``codes`` of
            those rows), then the known and held ones placed."""
            means, quats = self._integrate(g.means[moving], g.quats[moving], self.time, t, codes)
            means, quats = g.means.detach().index_copy(0, moving, means), g.quats.detach().index_copy(0, moving, quats)
            means, quats = self.known.place(means, quats, carried)
            return (means, quats) if held is None else pin(means, quats, *held)

        for it in range(cfg.velocity_iters):
            codes = self.codes(moving)
            means, quats = carry(codes)
            codes = torch.zeros(len(g.means), codes.shape[1], dtype=codes.dtype, device=self.device).index_copy(0, moving, codes)
            loss = self._loss(frame, self._views(views, it), means, quats) + self._geometry_loss(means, observed, codes)
            if reason := self._step(loss, [self._velocity_optimizer, self._pose_optimizer], losses):
                return reason
        with torch.no_grad():
            means, quats = carry(self.codes(moving))
            g.means.copy_(means)
            g.quats.copy_(quats)
        for it in range(cfg.refine_iters):
            loss = self._loss(frame, self._views(views, cfg.velocity_iters + it))
            if reason := self._step(loss, [self._refine_optimizer], losses):
                return reason
        if held is not None:
            with torch.no_grad():
                g.means[held[0]] = held[1]
                g.quats[held[0]] = held[2]
        return None

    def _step(self, loss: torch.Tensor, optimizers: list, losses: list[float]) -> str | None:
        """One optimiser step on ``loss``, unless it diverged: then the reason, and no step."""
        value, factor = float(loss.detach()), self.config.update.divergence_factor
        if not math.isfinite(value):
            return f"non-finite loss {value}"
        if losses and value > factor * losses[0]:
            return f"loss {value:.4g} exceeds {factor:g}x the update's first loss {losses[0]:.4g}"
        losses.append(value)
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        for opt in optimizers:
            opt.step()
        return None

    def _views(self, views: torch.Tensor, it: int) -> torch.Tensor:
        """The ``views`` cameras of iteration ``it``, cycling through all of them."""
        n = self.config.update.views
        return views[(torch.arange(n) + it * n) % len(views)].unique()

    # ---- f_vel --------------------------------------------------------------------------------
    def codes(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """[N, K (+ 1)] every Gaussian's slot weights of ``f_vel`` (last slot static), or [n, K (+ 1)]
        those of the Gaussians ``rows`` [n] alone."""
        g0, offsets = self.canonical_means, None if self.label_codes is None else self.label_codes()
        if rows is not None:
            g0, offsets = g0.index_select(0, rows), None if offsets is None else offsets.index_select(0, rows)
        return self.field.codes(g0, offsets)

    def _integrate(self, means, quats, t0: float, t1: float, codes: torch.Tensor | None = None):
        """Carry Gaussians from t0 to t1 (s) through f_vel (their positions alone with ``quats``
        None), with the slot weights ``codes`` (default: :meth:`codes`; an iteration that
        integrates several times computes them once).
        The times enter as 0-d tensors and the step count as a constant, so a compiled
        ``_advance`` is reused across frames."""
        times = torch.tensor([t0, t1], dtype=means.dtype, device=self.device)
        codes = self.codes() if codes is None else codes
        return self._advance(codes, means, quats, times[0], times[1], self._steps(t0, t1))

    def _steps(self, t0: float, t1: float) -> int:
        return max(1, round(self.config.update.integration_steps * abs(t1 - t0) / self.config.frame_dt))

    def _advance_eager(self, codes, means, quats, t0: torch.Tensor, t1: torch.Tensor, steps: int):
        components = self.field.from_codes(codes, torch.stack(rk2_times(t0, t1, steps)))
        return integrate(components, means, quats, t0, t1, steps)

    # ---- the terms of ours -------------------------------------------------------------------
    def _observed_points(self, seen) -> tuple[torch.Tensor, torch.Tensor]:
        """Up to ``points_per_iter`` of the frame's back-projected points (``seen``) [M, 3] and their ids [M]."""
        points, _, labels = seen
        pick = torch.randperm(len(points), generator=self.generator)[:self.config.update.points_per_iter]
        return points[pick.to(points.device)], labels[pick.to(labels.device)]

    def _geometry_loss(self, means: torch.Tensor, observed, codes: torch.Tensor) -> torch.Tensor | float:
        """The weighted point, rigidity and history terms of the velocity stage (0.0 where all
        are off); ``codes`` [N, K (+ 1)] are the iteration's slot weights (zero rows where
        :attr:`held`, which the history term leaves out)."""
        cfg, loss = self.config.update, 0.0
        if observed is not None:
            loss = loss + cfg.lambda_points * point_loss(means, self.gaussians.labels, *observed)
        if self.neighbours is not None:
            loss = loss + cfg.lambda_rigidity * rigidity_loss(means, self.neighbours, self.rest_distances)
        if cfg.velocity_window > 0 and len(self.history) > 1:
            loss = loss + cfg.lambda_history * self._history_loss(codes)
        return loss

    def _history_loss(self, codes: torch.Tensor | None = None) -> torch.Tensor:
        """Mean distance (m) between each committed state of :attr:`history` and the oldest one
        carried to its time through ``f_vel``: f_vel must reproduce the model's own recent track,
        not only the last frame interval, so that its present velocity is not one interval's.
        Over the Gaussians of :attr:`history_rows` (each one's track depends on its own code and
        position alone, so a subset is an unbiased sample of the whole) but those held now or in
        any of the history's intervals (:attr:`held`, :attr:`held_history`). ``codes`` [N, K (+ 1)]
        are the slot weights of the iteration (default: those of the rows taken, computed here)."""
        held = torch.stack([self.held, *self.held_history]).any(0)
        rows = self.history_rows[~held[self.history_rows]]
        intervals = list(zip(self.history, self.history[1:]))
        steps = [self._steps(before.time, after.time) for before, after in intervals]
        times = torch.tensor([t for (before, after), n in zip(intervals, steps) for t in rk2_times(before.time, after.time, n)],
                             dtype=self.canonical_means.dtype, device=self.device)
        codes = self.codes(rows) if codes is None else codes[rows]
        components = self.field.from_codes(codes, times).split([2 * n for n in steps])  # one call of the time MLP
        means, loss = self.history[0].means[rows], 0.0
        for (before, after), values, n in zip(intervals, components, steps):
            means, _ = integrate(values, means, None, before.time, after.time, n)
            loss = loss + torch.linalg.norm(means - after.means[rows], dim=-1).mean()
        return loss / len(intervals)
