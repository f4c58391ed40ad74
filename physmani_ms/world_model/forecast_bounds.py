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
"""

from __future__ import annotations

import torch

from physmani_ms.world_model.evaluation import EpisodeTruth
from physmani_ms.world_model.streams import Stream

RULES = ("static", "const_vel_1", "const_vel_w", "const_acc")


def extrapolation_errors(centroids: torch.Tensor, horizons=(1, 5, 10), window: int = 5) -> dict[str, dict[int, float]]:
    """{rule: {h: mean over start frames of |rule's forecast - c_{k+h}|}} (m) for the true
    ``centroids`` [F, 3]; rules as in the module docstring."""
    c = centroids.detach().double().cpu()
    if window < 1:
        raise ValueError(f"window={window!r}: must be at least 1 frame")
    first, last = max(window, 2), len(c) - 1 - max(horizons)
    if last < first:
        raise ValueError(f"{len(c)} frames: need more than {first + max(horizons)} for window {window} and horizons {tuple(horizons)}")
    k = torch.arange(first, last + 1)
    d1, dw = c[k] - c[k - 1], (c[k] - c[k - window]) / window
    acc = c[k] - 2 * c[k - 1] + c[k - 2]
    errors = {rule: {} for rule in RULES}
    for h in horizons:
        forecasts = {"static": c[k], "const_vel_1": c[k] + h * d1, "const_vel_w": c[k] + h * dw,
                     "const_acc": c[k] + h * (d1 + acc / 2) + h * h * acc / 2}
        for rule, forecast in forecasts.items():
            errors[rule][h] = float(torch.linalg.norm(forecast - c[k + h], dim=-1).mean())
    return errors


def true_target_centroids(stream: Stream, image_size: int | None = 64) -> torch.Tensor:
    """[F, 3] the true centroid, at every frame, of the target's points seen at frame 0 (at
    ``image_size``, as ``wm-eval`` sees them), each attached to the target's body there."""
    truth = EpisodeTruth(stream, image_size)
    points = truth.target_points[0]
    attached = truth.attach(points, torch.full((len(points),), stream.target_id))
    return torch.stack([attached.at(k).double().mean(0) for k in range(len(truth))])
