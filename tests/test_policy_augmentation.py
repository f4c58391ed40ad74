"""The SE(2) augmentation against scipy: points, TCP poses and waypoints move by the rigid motion
(turn about the vertical axis through the centre, then the shift), and the velocity the moved
components give at a moved point is the original velocity there, turned."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.policy.augmentation import apply_motions, draw_motions
from physmani_ms.policy.observation import PolicyObservation

CENTRE = (0.1, -0.05)


def _wxyz(rotation: Rotation) -> np.ndarray:
    return np.roll(rotation.as_quat(), 1, axis=-1)


def _velocity(components: np.ndarray, p: np.ndarray) -> np.ndarray:
    """v(p) = t + w x p of components [t_x, t_y, t_z, w_z, w_y, w_x]."""
    return components[..., :3] + np.cross(components[..., [5, 4, 3]], p)


def test_the_scene_and_its_label_move_as_one_rigid_motion():
    g = torch.Generator().manual_seed(0)
    b, n = 3, 50
    quats = torch.tensor(_wxyz(Rotation.random(b * 4, random_state=0)), dtype=torch.float32).reshape(b, 4, 4)
    obs = PolicyObservation(
        rgb=torch.zeros((b, 1, 2, 2, 3), dtype=torch.uint8), xyz=torch.rand((b, 1, 2, 2, 3), generator=g) - 0.5,
        valid=torch.ones((b, 1, 2, 2), dtype=torch.bool), segmentation=torch.zeros((b, 1, 2, 2), dtype=torch.int16),
        proprio=torch.cat([torch.rand((b, 3, 3), generator=g), quats[:, :3], torch.rand((b, 3, 1), generator=g)], -1),
        gaussians=torch.rand((b, n, 3), generator=g) - 0.5, components=torch.randn((b, n, 6), generator=g))
    waypoints = torch.cat([torch.rand((b, 1, 3), generator=g), quats[:, 3:], torch.ones((b, 1, 1))], -1)
    motions = draw_motions(b, 1.0, 0.05, g)
    moved, moved_waypoints, _ = apply_motions(obs, waypoints, motions, CENTRE)
    _, _, moved_targets = apply_motions(obs, waypoints, motions, CENTRE, targets=waypoints[:, 0, :7])
    torch.testing.assert_close(moved_targets, moved_waypoints[:, 0, :7])  # a target pose moves as a waypoint's
    _, _, moved_bodies = apply_motions(obs, waypoints, motions, CENTRE, targets=waypoints[:, [0, 0], :7])
    torch.testing.assert_close(moved_bodies, moved_waypoints[:, [0, 0], :7])  # [B, K, 7]: each as one
    c = np.array([*CENTRE, 0.0])
    for i in range(b):
        turn = Rotation.from_euler("z", float(motions["yaw"][i]))
        d = np.array([*motions["shift"][i].tolist(), 0.0])
        move = lambda p: turn.apply(np.asarray(p, dtype=np.float64) - c) + c + d  # noqa: E731
        np.testing.assert_allclose(moved.xyz[i].reshape(-1, 3).numpy(), move(obs.xyz[i].reshape(-1, 3).numpy()), atol=1e-6)
        for before, after in ((obs.proprio[i], moved.proprio[i]), (waypoints[i], moved_waypoints[i])):
            np.testing.assert_allclose(after[:, :3].numpy(), move(before[:, :3].numpy()), atol=1e-6)
            expected = _wxyz(turn * Rotation.from_quat(np.roll(before[:, 3:7].numpy(), -1, axis=-1)))
            np.testing.assert_allclose(np.abs((after[:, 3:7].numpy() * expected).sum(-1)), 1, atol=1e-6)
            np.testing.assert_array_equal(after[:, 7:].numpy(), before[:, 7:].numpy())
        p = obs.gaussians[i].numpy().astype(np.float64)
        np.testing.assert_allclose(moved.gaussians[i].numpy(), move(p), atol=1e-6)
        comps = obs.components[i].numpy().astype(np.float64)
        np.testing.assert_allclose(_velocity(moved.components[i].numpy().astype(np.float64), move(p)),
                                   turn.apply(_velocity(comps, p)), atol=1e-5)
    assert torch.equal(moved.rgb, obs.rgb) and torch.equal(moved.valid, obs.valid)
