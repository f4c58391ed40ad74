"""The canonical stage at t = 0 (paper Appendix A.1): the Gaussians whose count every later update
keeps, fitted to the first frame, and the optimisers of the online stage.

A stage of :class:`~physmani_ms.world_model.online.WorldModel` (a mixin over its state; settings
``config.canonical`` and ``config.lr``). N Gaussians are drawn from the frame's depth (with
``native_init``, its points at the frame's own resolution, so that a small body gets its
``min_per_label``), ``iters`` iterations of Eq. 4 run on ``views`` random views each, and at
``densify_at`` the Gaussians with the largest accumulated position gradients are split, so that
exactly ``densify_to`` remain and every update has static shapes.
"""

from __future__ import annotations

import math

import torch

from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame, as_frame
from physmani_ms.world_model.known_bodies import KnownBodies, PoseMap, check_known_poses
from physmani_ms.world_model.losses import neighbour_distances, render_loss, rigidity_neighbours
from physmani_ms.world_model.rasterizer import render
from physmani_ms.world_model.still_bodies import StillBodies
from physmani_ms.world_model.velocity_field import LabelCodes


class CanonicalStage:
    def fit_canonical(self, frame: RGBDFrame | dict, known_poses: PoseMap | None = None) -> float:
        """Fit the canonical Gaussians to the frame (or point-cloud observation, :meth:`prepare`)
        at t = 0; returns the final loss. ``known_poses``: see :meth:`update`. With ``register``,
        the fitted Gaussians of each id are then moved by the ICP onto the frame's points of it;
        with ``offset_points``, the ICP's offset of each id is measured instead (:meth:`seen_points`)."""
        cfg = self.config.canonical
        raw = as_frame(frame)
        frame = self.prepare(raw)
        check_known_poses(self.config.known_poses, known_poses)
        drawn_from = raw if cfg.native_init else frame
        self.gaussians = Gaussians.from_frame(drawn_from.to("cpu"), cfg.num_gaussians, generator=self.generator,
                                              init_scale=cfg.init_scale, min_per_label=cfg.min_per_label).to(self.device)
        self.viewmats, self.Ks = frame.viewmats, frame.Ks
        self.width, self.height = frame.size
        loss = self._fit_properties(frame)
        self.point_offsets = {}  # none yet: the ICPs below take the raw points
        seen = self.seen_points(raw) if cfg.register or cfg.offset_points else None
        if cfg.register:
            labels = self.gaussians.labels
            means, quats = self._icp(seen, {label: labels == label for label in labels.unique().tolist()})
            with torch.no_grad():
                self.gaussians.means.copy_(means)
                self.gaussians.quats.copy_(quats)
        if cfg.offset_points:
            self.point_offsets = self._point_offsets(seen)
        self.canonical_means = self.gaussians.means.detach().clone()
        update = self.config.update
        self.neighbours = (rigidity_neighbours(self.canonical_means, self.gaussians.labels, update.rigidity_neighbours)
                           if update.lambda_rigidity > 0 else None)
        self.rest_distances = None if self.neighbours is None else neighbour_distances(self.canonical_means, self.neighbours)
        self.time = 0.0
        self.known = KnownBodies(self.gaussians.labels, known_poses, self.device)
        unknown = set(self.gaussians.labels.unique().tolist()) - set(self.known.ids.tolist())
        self.still_bodies = (StillBodies(raw.to("cpu"), unknown, update.still_depth_tol, update.still_fraction,
                                         update.still_min_pixels)
                             if update.hold_still and raw.segmentation is not None else None)  # no ids: none held
        self.history_rows = self._history_rows()
        self.held = torch.zeros(len(self.gaussians), dtype=torch.bool, device=self.device)
        self.history = [self.current()]
        self._make_online_optimisers()
        return loss

    def _fit_properties(self, frame: RGBDFrame) -> float:
        """The canonical iterations with the densification split; returns the last loss."""
        cfg = self.config.canonical
        optimizer = self._property_optimizer()
        grad_accum = torch.zeros(len(self.gaussians), device=self.device)
        loss = torch.tensor(math.nan)
        for it in range(cfg.iters):
            views = torch.randperm(len(frame.viewmats), generator=self.generator)[:cfg.views]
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

    def _history_rows(self) -> torch.Tensor:
        """[n] the rows of the Gaussians the history term carries: every one not of a known body,
        or with ``update.history_gaussians`` a fixed random subset of them, sorted."""
        free = (~self.known.mask).nonzero()[:, 0]
        count = self.config.update.history_gaussians
        if count <= 0 or count >= len(free):
            return free
        pick = torch.randperm(len(free), generator=self.generator)[:count].to(free.device)
        return free[pick].sort().values

    def _property_optimizer(self) -> torch.optim.Optimizer:
        lr, g = self.config.lr, self.gaussians
        return torch.optim.Adam([
            {"params": [g.means], "lr": lr.means},
            {"params": [g.log_scales], "lr": lr.log_scales},
            {"params": [g.quats], "lr": lr.quats},
            {"params": [g.opacity_logits], "lr": lr.opacity},
            {"params": [g.colors], "lr": lr.colors},
        ])

    def _make_online_optimisers(self) -> None:
        """The update's three optimisers: the pose at t' (velocity stage), ``f_vel`` (with the
        label codes), and every property (the T' refinement)."""
        cfg = self.config.update
        self._pose_optimizer = torch.optim.Adam([self.gaussians.means, self.gaussians.quats], lr=cfg.lr_pose)
        code_params = [*self.field.code_in.parameters(), *self.field.code_hidden.parameters(),
                       *self.field.code_out.parameters(), *self.field.code_head.parameters()]
        self.label_codes = (LabelCodes(self.gaussians.labels, self.field.config.num_codes + int(self.field.config.static_slot))
                            if cfg.label_codes else None)
        self._velocity_optimizer = torch.optim.Adam([
            {"params": code_params, "lr": cfg.lr_velocity * cfg.code_lr_ratio},
            {"params": self.field.weight_mlp.parameters(), "lr": cfg.lr_velocity},
            *([{"params": self.label_codes.parameters(), "lr": cfg.lr_label_codes}] if self.label_codes else []),
        ], foreach=True)  # f_vel's ~30 tensors in one call per group: the same numbers as the loop's, in less time
        self._refine_optimizer = self._property_optimizer()

    def _loss(self, frame: RGBDFrame, views: torch.Tensor, means=None, quats=None) -> torch.Tensor:
        """Eq. 4 on the cameras ``views`` of the (prepared) frame, for the Gaussians at ``means``
        / ``quats`` (default: where they are)."""
        width, height = frame.size
        out = render(self.gaussians, frame.viewmats[views], frame.Ks[views], width, height, means=means, quats=quats,
                     backend=self.config.rasterizer)
        return render_loss(out.rgb, out.depth, frame.rgb[views], frame.depth[views],
                           lambda_ssim=self.config.lambda_ssim, depth_scale=self.config.depth_scale)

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
