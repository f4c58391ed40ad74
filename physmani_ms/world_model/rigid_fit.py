"""The rigid motion that best carries one point set onto its matched points (least squares).

Horn's closed form ("Closed-form solution of absolute orientation using unit quaternions", 1987):
with both sets centred on their centroids, the rotation's wxyz quaternion is the eigenvector of
the largest eigenvalue of a symmetric 4 x 4 matrix built from their cross-covariance, and the
translation carries the rotated source centroid onto the target's. The result is always a proper
rotation (no reflection).

Where the points leave the rotation undetermined (a few points, or points on a line, about whose
axis any turn fits as well), ``damping`` adds that multiple of the sets' spread to the identity's
entry, so that the smallest of the equally good rotations is chosen rather than an arbitrary one;
where the rotation is determined, it shortens the turn by about ``damping`` of it (1e-3: a
milliradian in a radian), and 0 gives the exact least-squares fit.
Points [M, 3] in any one frame (m); quaternions wxyz.
"""

from __future__ import annotations

import torch

from physmani_ms.rotations import quat_to_matrix


def rigid_fit(source: torch.Tensor, target: torch.Tensor, damping: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotation q [4] (wxyz) and translation t [3] minimising sum |R(q) source_i + t - target_i|^2
    over matched rows of ``source`` and ``target`` [M, 3] (M >= 1)."""
    q, t = rigid_fits(source, target, torch.zeros(len(source), dtype=torch.long, device=source.device), 1, damping)
    return q[0], t[0]


def rigid_fits(source: torch.Tensor, target: torch.Tensor, groups: torch.Tensor, num_groups: int,
               damping: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`rigid_fit` of each group of rows at once: ``groups`` [M] (ints in [0, G)) says which
    of ``num_groups`` = G fits each matched row of ``source`` and ``target`` [M, 3] belongs to.
    Returns q [G, 4] (wxyz, w >= 0) and t [G, 3]; a group with no rows gets the identity."""
    if source.shape != target.shape or source.ndim != 2 or source.shape[-1] != 3 or len(source) == 0:
        raise ValueError(f"rigid_fit needs two [M, 3] point sets with M >= 1; got {tuple(source.shape)} and {tuple(target.shape)}")
    source, target = source.double(), target.double()
    # Each index_add_ below sums every column of a row in the same order, so one call over stacked
    # columns gives the same sums as one call per quantity.
    sums = group_sums(torch.cat([torch.ones_like(source[:, :1]), source, target], -1), groups, num_groups)
    count = sums[:, 0]
    cs, ct = (sums[:, 1:] / count.clamp_min(1)[:, None]).split(3, -1)
    a, b = source - cs.index_select(0, groups), target - ct.index_select(0, groups)
    spread = (a.square().sum(-1) + b.square().sum(-1)) / 2
    sums = group_sums(torch.cat([(a[:, :, None] * b[:, None, :]).reshape(-1, 9), spread[:, None]], -1), groups, num_groups)
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz, spread = sums.unbind(-1)  # S[g, i, j] = sum over the group of a_i b_j
    N = torch.stack([
        torch.stack([sxx + syy + szz, syz - szy, szx - sxz, sxy - syx], -1),
        torch.stack([syz - szy, sxx - syy - szz, sxy + syx, szx + sxz], -1),
        torch.stack([szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy], -1),
        torch.stack([sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz], -1),
    ], -2)
    N[:, 0, 0] += damping * spread + (count == 0)  # empty: identity
    q = torch.linalg.eigh(N).eigenvectors[..., -1]
    q = torch.where(q[:, :1] >= 0, q, -q)
    t = ct - torch.einsum("gij,gj->gi", quat_to_matrix(q), cs)
    return q.float(), t.float()


def group_sums(x: torch.Tensor, groups: torch.Tensor, num_groups: int) -> torch.Tensor:
    """[G, ...] the sum in float64 of the rows of ``x`` [M, ...] in each group (``groups`` [M]
    in [0, G)); zero for a group with no rows."""
    return torch.zeros(num_groups, *x.shape[1:], dtype=torch.float64, device=x.device).index_add_(0, groups, x.double())


def group_means(x: torch.Tensor, groups: torch.Tensor, num_groups: int) -> torch.Tensor:
    """[G, D] the mean of the rows of ``x`` [M, D] in each group (zero for a group with no
    rows), summed in float64 (a float32 running sum of 10^4 points is off by about 10^-4 of
    them) and returned in ``x``'s dtype."""
    count = group_sums(torch.ones_like(x[:, 0]), groups, num_groups)
    return (group_sums(x, groups, num_groups) / count.clamp_min(1)[:, None]).to(x.dtype)
