"""The reference predictors against closed forms: on a synthetic body moving at a constant
velocity and spin, with waypoints at a fixed offset from where it will be, ``target_velocity`` is
exact and ``target_offset`` is off by the distance the body travels (|v| k dt); ``hold`` and
``tcp_velocity`` against a TCP moving on a line. And the bodies read from the demos' env states:
the phase's body is the moving target's pose of ``observations.h5`` at that frame, and its
velocity is the finite difference of the recorded poses around the step."""

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from physmani_ms.data.dataset import DemoDataset
from physmani_ms.policy.references import ReferencePredictors, SampleStates, sample_states
from physmani_ms.policy.validation import waypoint_errors

DT = 0.05
J = 5


def _wxyz(rotation: Rotation) -> np.ndarray:
    return np.roll(rotation.as_quat(), 1, axis=-1)


def _synthetic(n: int, rng: np.random.Generator):
    """n samples of one task and phase: a body at a random pose, moving at a random velocity
    (xy uniform in +-0.2 m/s) and spinning at a random rate about z (+-1 rad/s); the waypoint k
    steps ahead is the body's pose then, shifted by (0, 0, 0.05) m in the world and turned by a
    fixed body-frame rotation. The TCP moves 1 cm per step along x with a fixed orientation."""
    velocities = np.concatenate([rng.uniform(-0.2, 0.2, (n, 2)), np.zeros((n, 3)), rng.uniform(-1, 1, (n, 1))], axis=1)
    grip = Rotation.from_euler("x", 180, degrees=True)
    body = np.concatenate([rng.uniform(-0.2, 0.2, (n, 3)), _wxyz(Rotation.random(n, random_state=1))], axis=1)
    offsets = np.broadcast_to(np.arange(1, J + 1), (n, J)).astype(np.int64)
    waypoints = np.zeros((n, J, 8))
    for i in range(n):
        v, w = velocities[i, :3], velocities[i, 3:]
        for j, k in enumerate(offsets[i]):
            later = Rotation.from_rotvec(w * k * DT) * Rotation.from_quat(np.roll(body[i, 3:], -1))
            waypoints[i, j, :3] = body[i, :3] + v * k * DT + [0, 0, 0.05]
            waypoints[i, j, 3:7] = _wxyz(later * grip)
            waypoints[i, j, 7] = 1.0
    tcp = np.concatenate([rng.uniform(-0.2, 0.2, (n, 3)), np.tile(_wxyz(grip), (n, 1))], axis=1)
    previous = tcp.copy()
    previous[:, 0] -= 0.01
    states = SampleStates(env_ids=["PhysManiPickCube-v1"] * n, phase=np.zeros(n, dtype=int), tcp=tcp,
                          tcp_previous=previous, last_open=np.ones(n, dtype=bool), body=body,
                          body_velocity=velocities)
    return states, waypoints, offsets


def test_the_references_are_the_closed_forms():
    rng = np.random.default_rng(0)
    train_states, train_waypoints, offsets = _synthetic(40, rng)
    fitted = ReferencePredictors(train_states, train_waypoints, offsets)
    states, truth, offsets = _synthetic(10, rng)
    predicted = fitted.predict(states, offsets)

    exact = waypoint_errors(predicted["target_velocity"], truth)
    assert exact["position_cm"] < 1e-6 and exact["rotation_deg"] < 1e-4 and exact["openness"] == 1.0

    # the still body's mean offset holds the train samples' mean travel: each is off by the rest
    mean_v = train_states.body_velocity[:, :3].mean(0)
    travelled = 100 * np.linalg.norm(states.body_velocity[:, :3] - mean_v, axis=1)[:, None] * DT * np.arange(1, J + 1)
    still = waypoint_errors(predicted["target_offset"], truth)
    np.testing.assert_allclose(still["per_waypoint"]["position_cm"], travelled.mean(0), rtol=1e-6)

    line = states.tcp[:, None, :3] + np.array([0.01, 0, 0]) * offsets[..., None]
    np.testing.assert_allclose(predicted["tcp_velocity"][..., :3], line, atol=1e-12)
    np.testing.assert_allclose(predicted["hold"][..., :3], np.broadcast_to(states.tcp[:, None, :3], line.shape))
    for name in ("hold", "tcp_velocity"):  # the TCP does not turn: both keep its orientation
        np.testing.assert_allclose(np.abs((predicted[name][..., 3:7] * states.tcp[:, None, 3:]).sum(-1)), 1, atol=1e-9)


def test_the_bodies_are_the_recorded_moving_target(pickcube_demos):
    """Pick Cube's phase body is the cube before and after the grasp: at every frame, the pose the
    replay reads is the frame's recorded target pose, and its velocity the central difference of
    the cube's recorded poses over the steps t - 1 and t + 1 (a few mm/s apart)."""
    dataset = DemoDataset(pickcube_demos, "train", action="chunk", horizon=J)
    indices = list(range(len(dataset)))
    states = sample_states(dataset, indices, [dataset.labels(i) for i in indices], progress=False)
    assert len(indices) >= 4
    checked = 0
    for row, i in enumerate(indices):
        task_dir, name, step = dataset.samples[i]
        with h5py.File(task_dir / "observations.h5", "r") as obs, h5py.File(task_dir / "trajectory.h5", "r") as traj:
            frame = int(np.searchsorted(obs[name]["step"][:], step))
            np.testing.assert_allclose(states.body[row, :3], obs[name]["target_pose"][frame, :3], atol=1e-6)
            assert abs(abs(np.dot(states.body[row, 3:], obs[name]["target_pose"][frame, 3:])) - 1) < 1e-5
            cube = traj[name]["env_states/actors/cube"][:, :3].astype(np.float64)
        if 0 < step < len(cube) - 1:
            central = (cube[step + 1] - cube[step - 1]) / (2 * DT)
            assert np.linalg.norm(states.body_velocity[row, :3] - central) < 0.01 + 0.1 * np.linalg.norm(central)
            checked += 1
    assert checked >= 2
    assert np.all(np.diff(states.phase[:3]) >= 0)
