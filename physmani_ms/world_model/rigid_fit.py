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
    if source.shape != target.shape or source.ndim != 2 or source.shape[-1] != 3 or len(source) == 0:
        raise ValueError(f"rigid_fit needs two [M, 3] point sets with M >= 1; got {tuple(source.shape)} and {tuple(target.shape)}")
    source, target = source.double(), target.double()
    cs, ct = source.mean(0), target.mean(0)
    a, b = source - cs, target - ct
    S = a.T @ b  # S[i, j] = sum a_i b_j
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S.tolist()
    N = torch.tensor([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ], dtype=torch.float64)
    N[0, 0] += damping * float((a.square().sum() + b.square().sum()) / 2)
    q = torch.linalg.eigh(N).eigenvectors[:, -1]
    q = q if q[0] >= 0 else -q
    return q.float(), (ct - quat_to_matrix(q) @ cs).float()
