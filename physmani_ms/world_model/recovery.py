"""After each update, Gaussians that have lost what is seen of their body are moved back onto its
points: collapse recovery and relocation (ours over the paper; ``docs/world_model.md``).

A stage of :class:`~physmani_ms.world_model.online.WorldModel` (a mixin over its state; settings
``config.recovery``). Both run an ICP of each id's Gaussians onto the frame's points of that id
(:meth:`RecoveryStage._icp`), which turns an id by at most ``max_spin`` x ``frame_dt`` per
update: a thin or symmetric body's few points leave big turns about its axes open.

- collapse: an id whose Gaussians sit on ``f_vel``'s static slot while the ICP moves them more
  than ``collapse_error`` has its codes reset and its Gaussians moved onto its points;
- relocation (``relocate_error`` > 0): any other id that the ICP moves more than
  ``relocate_error`` (a grasped cube lifted faster than ``f_vel`` follows) is left where the ICP
  moved it.

After either, the moved state becomes the committed present and ``f_vel`` is refitted to the
history with the catch-up in it, so that it holds the track's velocity.
"""

from __future__ import annotations

import logging

import torch

from physmani_ms.rotations import quat_multiply, quat_to_matrix
from physmani_ms.world_model.losses import nearest_same_label
from physmani_ms.world_model.rigid_fit import group_means, rigid_fits

log = logging.getLogger(__name__)


def clamp_turn(q: torch.Tensor, budget: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotations q [G, 4] (wxyz, w >= 0) each shortened about its own axis to at most its
    ``budget`` [G] (rad), and the budgets left after them."""
    angle = 2 * torch.acos(q[:, 0].clamp(max=1.0))
    turn = torch.minimum(angle, budget.to(angle))
    axis = torch.nn.functional.normalize(q[:, 1:], dim=-1)
    short = torch.cat([torch.cos(turn / 2)[:, None], axis * torch.sin(turn / 2)[:, None]], -1)
    return torch.where((angle > turn)[:, None], short, q), budget - turn


def icp_sample(seen, cap: int):
    """``seen`` (points [M, 3], colours [M, 3], ids [M]) with at most ``cap`` points of each id,
    evenly spaced in their order (pixel order, camera by camera); all of them with ``cap`` = 0."""
    points, colours, labels = seen
    if cap <= 0:
        return seen
    keep = torch.zeros(len(labels), dtype=torch.bool)
    for label in labels.unique().tolist():
        rows = (labels == label).nonzero()[:, 0]
        if len(rows) > cap:
            rows = rows[torch.linspace(0, len(rows) - 1, cap).round().long()]
        keep[rows] = True
    return points[keep], colours[keep], labels[keep]


class RecoveryStage:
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

        After either, the committed present becomes the moved state and f_vel is refitted to the
        track (:meth:`_fit_history`). The history is kept: emptying it would take every other id's
        track forecast away for the next updates (a robot link collapses a few times in a Place
        Cup episode). An id on the static slot is never relocated: if it has moved, that is a
        collapse, which relocation would hide, and if it has not, its shift is the nearest-point
        offsets' bias where the view of it changes.

        Both take the whole ICP's move, since one step underestimates a motion: most of a body's
        points still lie near some of its Gaussians. The other ids are left where they were."""
        cfg, g = self.config.recovery, self.gaussians
        seen = icp_sample(seen, cfg.icp_points)
        known = set(self.known.ids.tolist())
        present = set(seen[2].unique().tolist()) & set(g.labels.unique().tolist())
        static = self.on_static_slot(present - known)
        moving = sorted(label for label in present - known if label in static or cfg.relocate_error > 0)
        if not moving:
            return [], []
        mine = {label: g.labels == label for label in moving}
        means, quats = self._icp(seen, mine)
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
    def _nearest_targets(self, points: torch.Tensor, labels: torch.Tensor, means: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """For each of the frame's points [m, 3] (ids [m], each an id of the Gaussians; on the
        CPU): the row [m] of ``means`` [N, 3] of the nearest Gaussian of its id, and the point
        [m, 3] (on the CPU) pulled to within 5 cm of that Gaussian, so that a few stray points
        cannot drag a body."""
        means = means.cpu()
        rows = nearest_same_label(points, labels, means, self.gaussians.labels.cpu()).cpu()
        offset = points - means[rows]
        norm = torch.linalg.norm(offset, dim=-1, keepdim=True)
        return rows, means[rows] + offset * (0.05 / norm.clamp_min(0.05))

    def on_static_slot(self, labels) -> set[int]:
        """Of the ids ``labels``, those whose Gaussians sit on the static slot (mean weight over
        ``collapse_static``): with :class:`LabelCodes`, the id's own Gaussians; without, every
        Gaussian, since f_code can then only collapse and recover as a whole. None of them with a
        field that has no static slot."""
        threshold = self.config.recovery.collapse_static
        if not self.field.config.static_slot:
            return set()
        if self.label_codes is None:
            return set(labels) if float(self.codes().detach()[:, -1].mean()) > threshold else set()
        ids = torch.tensor(sorted(labels), dtype=self.gaussians.labels.dtype, device=self.device)
        rows = torch.isin(self.gaussians.labels, ids).nonzero()[:, 0]  # f_code on these rows alone
        static, mine = self.codes(rows).detach()[:, -1], self.gaussians.labels[rows]
        return {label for label in labels if float(static[mine == label].mean()) > threshold}

    @torch.no_grad()
    def _icp(self, seen, mine: dict[int, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``icp_steps`` ICP steps of each id's Gaussians (``mine``: id -> [N] bool mask) onto the
        frame's points of it (``seen``), all ids at once: each step matches every point to the
        id's nearest Gaussian (:meth:`_nearest_targets`) and applies to each id the rigid motion
        (:func:`rigid_fits`; with ``relocate_rotation=False`` its translation alone, the mean
        offset) that carries its matched Gaussians onto their points. An id with no points stays.
        Returns all the Gaussians' moved means [N, 3] and quats [N, 4] (wxyz); the Gaussians
        themselves are left as they are."""
        cfg, g = self.config.recovery, self.gaussians
        means, quats = g.means.detach().clone(), g.quats.detach().clone()
        ids = sorted(mine)
        G = len(ids)
        group = torch.full((len(means),), G, dtype=torch.long, device=means.device)  # row G: the identity
        for i, label in enumerate(ids):
            group[mine[label]] = i
        points, _, labels = seen
        table = torch.tensor(ids, dtype=labels.dtype)
        at = torch.searchsorted(table, labels).clamp(max=G - 1)
        keep = table[at] == labels
        points, labels, point_group = points[keep], labels[keep], at[keep]
        if len(points) == 0:
            return means, quats
        identity = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
        budget = torch.full((G,), cfg.max_spin * self.config.frame_dt)  # rad each id may still turn
        for _ in range(cfg.icp_steps):
            rows, targets = self._nearest_targets(points, labels, means)
            matched = means.cpu()[rows]
            q = rigid_fits(matched, targets, point_group, G)[0] if cfg.relocate_rotation else identity.expand(G, 4)
            q, budget = clamp_turn(q, budget)
            R = quat_to_matrix(q)
            t = group_means(targets, point_group, G) - torch.einsum("gij,gj->gi", R, group_means(matched, point_group, G))
            q, R, t = (torch.cat([x, y]).to(means) for x, y in ((q, identity), (R, torch.eye(3)[None]), (t, torch.zeros(1, 3))))
            means = torch.einsum("nij,nj->ni", R[group], means) + t[group]
            quats = quat_multiply(q[group], quats)
        return means, quats

    @torch.enable_grad()
    def _fit_history(self) -> None:
        """``refit_iters`` (default ``velocity_iters``) steps of f_vel on the history term alone (no
        rendering), so that the velocity it holds now is that of the track with the catch-up in it."""
        cfg, steps = self.config.update, self.config.recovery.refit_iters
        if cfg.velocity_window == 0 or len(self.history) < 2:
            return
        for _ in range(cfg.velocity_iters if steps is None else steps):
            loss = self._history_loss()
            self._velocity_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._velocity_optimizer.step()

    def _reset_label_codes(self, labels: list[int]) -> None:
        """Give each id's Gaussians the mean code logits of a fresh field (zeros and the static
        bias), whatever f_code now says for them; its optimiser moments are cleared."""
        param = self.label_codes.logits
        raw = self.field.codes_logits(self.canonical_means)
        fresh = torch.zeros(raw.shape[-1], device=self.device)
        fresh[-1] = self.config.update.static_slot_bias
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
