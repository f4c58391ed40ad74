"""rigid_fit against scipy's Rotation: exact rigid motions are recovered, a noisy one matches
scipy's own least-squares rotation (Kabsch, align_vectors), and points on a line get the smallest
of the rotations that fit them equally well."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.rigid_fit import rigid_fit, rigid_fits


def as_scipy(q: torch.Tensor) -> Rotation:
    w, x, y, z = q.double().tolist()
    return Rotation.from_quat([x, y, z, w])  # scipy: xyzw


@pytest.mark.parametrize("rotvec", [(0.1, -0.2, 0.3), (2.5, 0.3, -1.0), (0.0, 0.0, 3.1)])
def test_an_exact_rigid_motion_is_recovered(rotvec):
    rng = np.random.default_rng(0)
    source = rng.normal(scale=0.05, size=(40, 3))
    truth, t = Rotation.from_rotvec(rotvec), np.array([0.1, -0.3, 0.02])
    target = truth.apply(source) + t
    source, target = torch.tensor(source, dtype=torch.float32), torch.tensor(target, dtype=torch.float32)
    q, fitted_t = rigid_fit(source, target, damping=0.0)
    assert float(q[0]) >= 0 and abs(float(q.norm()) - 1) < 1e-5
    assert (as_scipy(q) * truth.inv()).magnitude() < 1e-4
    np.testing.assert_allclose(fitted_t.numpy(), t, atol=1e-5)
    damped, _ = rigid_fit(source, target)  # the default damping pulls the turn toward none by ~1e-3 of it
    assert (as_scipy(damped) * truth.inv()).magnitude() < 2e-3 * truth.magnitude()
    assert as_scipy(damped).magnitude() <= truth.magnitude()


def test_a_noisy_motion_matches_scipys_least_squares_rotation():
    rng = np.random.default_rng(1)
    source = rng.normal(scale=0.05, size=(200, 3))
    target = Rotation.from_rotvec([0.3, 0.1, -0.2]).apply(source) + [0.05, 0.0, 0.1] + rng.normal(scale=0.01, size=(200, 3))
    q, t = rigid_fit(torch.tensor(source, dtype=torch.float32), torch.tensor(target, dtype=torch.float32), damping=0.0)
    reference, _ = Rotation.align_vectors(target - target.mean(0), source - source.mean(0))
    assert (as_scipy(q) * reference.inv()).magnitude() < 1e-4
    np.testing.assert_allclose(t.numpy(), target.mean(0) - reference.apply(source.mean(0)), atol=1e-5)


def test_points_on_a_line_are_not_spun_about_it():
    line = torch.linspace(-0.05, 0.05, 20)[:, None] * torch.tensor([[0.6, 0.8, 0.0]])
    q, t = rigid_fit(line, line + torch.tensor([0.01, -0.02, 0.03]))
    assert as_scipy(q).magnitude() < 1e-6
    np.testing.assert_allclose(t.numpy(), [0.01, -0.02, 0.03], atol=1e-6)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\[M, 3\]"):
        rigid_fit(torch.zeros(4, 3), torch.zeros(5, 3))


def test_groups_are_fitted_apart_and_an_empty_group_is_the_identity():
    rng = np.random.default_rng(2)
    truths = [(Rotation.from_rotvec(r), np.array(t)) for r, t in
              [((0.2, 0.0, -0.4), (0.1, 0.0, 0.0)), ((0.0, 1.5, 0.1), (-0.2, 0.3, 0.05)), ((-0.7, 0.2, 0.9), (0.0, 0.0, 0.4))]]
    groups = np.array([0] * 30 + [3] * 25 + [1] * 35)  # group 2 has no rows
    source = rng.normal(scale=0.05, size=(len(groups), 3)) + groups[:, None] * 0.3
    target = np.empty_like(source)
    for g, (rotation, t) in zip([0, 1, 3], truths):
        target[groups == g] = rotation.apply(source[groups == g]) + t
    q, t = rigid_fits(torch.tensor(source, dtype=torch.float32), torch.tensor(target, dtype=torch.float32),
                      torch.tensor(groups), 4, damping=0.0)
    assert q.shape == (4, 4) and t.shape == (4, 3)
    for g, (rotation, shift) in zip([0, 1, 3], truths):
        assert (as_scipy(q[g]) * rotation.inv()).magnitude() < 1e-4
        np.testing.assert_allclose(t[g].numpy(), shift, atol=1e-5)
    assert q[2].tolist() == [1.0, 0.0, 0.0, 0.0] and t[2].tolist() == [0.0, 0.0, 0.0]
