"""How far a forecast from the target's past motion can go: each rule below extrapolates the
target's *true* centroid from its true past, so these are the errors of a model that tracked
perfectly and forecast by that rule, and their ratios to ``static`` those of ``wm-eval``'s
trajectory ratio (ours / static) with perfect tracking; a model's own ratio also carries its
tracking error, in its forecast and in static's held state alike. Where the target's motion
changes after the frame a forecast starts from (the arm lifting the cube, a sled turning
round), no extrapolation of the past sees it.

Conventions: centroids [F, 3] in the world frame (m), one per frame, frame k at k * dt; a forecast
from frame k with horizon h predicts frame k + h. The rules, with d_w = (c_k - c_{k-w}) / w:

- ``static``: c_k (the target held still);
- ``const_vel_1``: c_k + h d_1 (the last interval's velocity);
- ``const_vel_w``: c_k + h d_w (``window`` frames; the track forecast's rigid velocity is that
  of its oldest committed state onto its newest, ``velocity_window`` frames apart);
- ``const_acc``: the quadratic through c_{k-2}, c_{k-1}, c_k, i.e. c_k + h (d_1 + a / 2) + h^2 a / 2
  with a = c_k - 2 c_{k-1} + c_{k-2}.

Every rule is scored over the same start frames, those with ``max(window, 2)`` frames behind
them and the largest horizon ahead.

A target that is a solid of revolution about an axis of its own (Insert Peg's peg, a cylinder on
a turntable, ``PhysManiEnv.moving_target_spin_axis``) shows nothing of its turn about that axis,
yet the truth of ``wm-eval`` attaches its points to its body, so that turn moves their true
centroid (by 2 r sin(theta / 2) for a centroid r off the axis, turned by theta).
:func:`spin_blind_errors` scores a tracker that knows the target's every pose but that turn
(:func:`without_spin`): its error at the present is a floor of the tracking error of a model
that knows the target only from what the cameras see of it, and its forecasts' ratio to its own
state held still that model's floor of ``wm-eval``'s ratio to static. (A model could beat it
only by a prior, e.g. that a body carried round by a turntable turns with it.)
"""

from __future__ import annotations

import torch

from physmani_ms.rotations import quat_conjugate, quat_multiply
from physmani_ms.world_model_eval.evaluation import EpisodeTruth
from physmani_ms.world_model_eval.streams import Stream

RULES = ("static", "const_vel_1", "const_vel_w", "const_acc")


def _start_frames(frames: int, horizons, window: int) -> torch.Tensor:
    """The start frames k that every rule is scored over (module docstring)."""
    if window < 1:
        raise ValueError(f"window={window!r}: must be at least 1 frame")
    first, last = max(window, 2), frames - 1 - max(horizons)
    if last < first:
        raise ValueError(f"{frames} frames: need more than {first + max(horizons)} for window {window} and horizons {tuple(horizons)}")
    return torch.arange(first, last + 1)


def extrapolation_errors(centroids: torch.Tensor, horizons=(1, 5, 10), window: int = 5) -> dict[str, dict[int, float]]:
    """{rule: {h: mean over start frames of |rule's forecast - c_{k+h}|}} (m) for the true
    ``centroids`` [F, 3]; rules as in the module docstring."""
    c = centroids.detach().double().cpu()
    k = _start_frames(len(c), horizons, window)
    d1, dw = c[k] - c[k - 1], (c[k] - c[k - window]) / window
    acc = c[k] - 2 * c[k - 1] + c[k - 2]
    errors = {rule: {} for rule in RULES}
    for h in horizons:
        forecasts = {"static": c[k], "const_vel_1": c[k] + h * d1, "const_vel_w": c[k] + h * dw,
                     "const_acc": c[k] + h * (d1 + acc / 2) + h * h * acc / 2}
        for rule, forecast in forecasts.items():
            errors[rule][h] = float(torch.linalg.norm(forecast - c[k + h], dim=-1).mean())
    return errors


def spin_blind_errors(true: torch.Tensor, blind: torch.Tensor, horizons=(1, 5, 10), window: int = 5) -> dict:
    """The spin-blind tracker's errors (m; module docstring) from the target's true centroids
    ``true`` [F, 3] and those under its spin-blind poses ``blind`` [F, 3], over the start frames
    of :func:`extrapolation_errors`: ``{"tracking": mean |blind_k - true_k|, "forecast": {h: mean
    |blind_{k+h} - true_{k+h}|}, "static": {h: mean |blind_k - true_{k+h}|}}``."""
    true, blind = true.detach().double().cpu(), blind.detach().double().cpu()
    k = _start_frames(len(true), horizons, window)
    gap = lambda a, b: float(torch.linalg.norm(a - b, dim=-1).mean())
    return {"tracking": gap(blind[k], true[k]), "forecast": {h: gap(blind[k + h], true[k + h]) for h in horizons},
            "static": {h: gap(blind[k], true[k + h]) for h in horizons}}


def without_spin(q0: torch.Tensor, q: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """The orientation q [4] (wxyz) of a body that was at q0 [4] at the canonical frame, less its
    turn since then about its own ``axis`` [3] (body frame): the body's rotation since then, in
    its own frame, Q = q0^-1 q, is split as swing * twist with the twist about ``axis`` (swing-twist
    decomposition), and the result is q0 * swing."""
    axis = axis.double() / axis.double().norm()
    relative = quat_multiply(quat_conjugate(q0.double()), q.double())
    twist = torch.cat([relative[:1], (relative[1:] @ axis) * axis])
    norm = twist.norm()
    if norm < 1e-12:  # a half turn about an axis normal to ``axis``: no twist to take out
        return q.double()
    return quat_multiply(q.double(), quat_conjugate(twist / norm))


def true_target_centroids(stream: Stream, image_size: int | None = 64, spin_axis=None) -> torch.Tensor:
    """[F, 3] the true centroid, at every frame, of the target's points seen at frame 0 (at
    ``image_size``, as ``wm-eval`` sees them), each attached to the target's body there; with
    ``spin_axis`` [3] (body frame), under the target's spin-blind poses (:func:`without_spin`)."""
    truth = EpisodeTruth(stream, image_size)
    points, target = truth.target_points[0], torch.tensor([stream.target_id])
    attachment = truth.attach(points, target.expand(len(points))).attachment
    q0 = stream.body_poses(0, target)[0, 3:]

    def pose(k: int) -> torch.Tensor:
        p = stream.body_poses(k, target)[0].double()
        return p if spin_axis is None else torch.cat([p[:3], without_spin(q0, p[3:], torch.as_tensor(spin_axis))])

    return torch.stack([attachment.at(pose(k).expand(len(points), 7)).double().mean(0) for k in range(len(truth))])
