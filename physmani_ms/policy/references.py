"""Reference predictors of the timed action: what a policy's validation error is compared with.

Each predicts a sample's waypoints [J, 8] (TCP p xyz world m, q wxyz, openness 1/0) at the
label's step offsets k (``physmani_ms/actions.py``: step t + k for a query at step t; one step is
:data:`STEP_SECONDS`) from what :meth:`~physmani_ms.data.dataset.DemoDataset.labels` gives and, for
the last two, the simulator's state at step t (privileged: analysis references only):

- ``hold``: the current TCP pose at every offset, the gripper as last commanded;
- ``tcp_velocity``: the TCP moved on at its velocity of the last step (position linearly, the
  rotation by its last step's turn, both k times), the gripper as last commanded;
- ``mean``: the train mean waypoint per task, phase (keyposes reached by step t) and waypoint
  index (position mean; rotation the sign-aligned normalised mean; openness the majority);
- ``target_offset``: the pose of the body the phase acts on (:data:`~physmani_ms.data.bodies.BODIES`: the object to grasp
  before a close command has been sent, the moving target after) plus the train mean offset per
  task, phase and index: the position in the world frame; the rotation in the body's frame
  where that fits the train samples better than ``mean``'s world-frame rotation, else that one
  (a symmetric body, such as a cube grasped at any of its four sides, has no one offset); the
  openness of ``mean``;
- ``target_velocity``: the same with the body moved on to step t + k by its true velocity at t
  (linear, and the turn of its angular velocity), offsets fitted against that moved body: the
  most a dynamics source can add to ``target_offset``.

The body's velocity is the oracle's (``policy/dynamics.py``): the motion law's for fixture links,
PhysX's for free bodies.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from mani_skill.trajectory.utils import index_dict
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from physmani_ms.data.bodies import BODIES, task_name
from physmani_ms.data.observations import batched_state
from physmani_ms.policy.dynamics import oracle_components
from physmani_ms.tasks.envs import make_task_env

REFERENCES = ("hold", "tcp_velocity", "mean", "target_offset", "target_velocity")
STEP_SECONDS = 0.05


@dataclass
class SampleStates:
    """What the references read of N samples: ``env_ids`` [N], ``phase`` [N], ``tcp`` and
    ``tcp_previous`` [N, 7] (TCP after steps t and t - 1), ``last_open`` [N] bool, ``body``
    [N, 7] (pose of the phase's body at step t) and ``body_velocity`` [N, 6] (its linear velocity
    at its pose's origin, m/s, then its angular velocity, rad/s, world frame)."""

    env_ids: list[str]
    phase: np.ndarray
    tcp: np.ndarray
    tcp_previous: np.ndarray
    last_open: np.ndarray
    body: np.ndarray
    body_velocity: np.ndarray


def sample_states(dataset, indices: list[int], labels: list[dict], progress: bool = True) -> SampleStates:
    """The :class:`SampleStates` of ``dataset``'s samples ``indices`` (``labels``: their
    ``DemoDataset.labels``), the bodies read by replaying each sample's recorded env state in a
    ``state``-mode env of its task."""
    body = np.zeros((len(indices), 7))
    velocity = np.zeros((len(indices), 6))
    by_task: dict[Path, list[int]] = {}
    for row, i in enumerate(indices):
        by_task.setdefault(dataset.samples[i][0], []).append(row)
    for task_dir, rows in tqdm(sorted(by_task.items()), desc="reference bodies", disable=not progress):
        env_id = json.loads((task_dir / "trajectory.json").read_text())["env_info"]["env_id"]
        env = make_task_env(env_id)
        try:
            env.reset(seed=0)
            task = env.unwrapped
            with h5py.File(task_dir / "trajectory.h5", "r") as trajs:
                for row in rows:
                    _, name, step = dataset.samples[indices[row]]
                    task.set_state_dict(batched_state(index_dict(trajs[name]["env_states"], int(step))))
                    obj = getattr(task, BODIES[task_name(env_id)][int(labels[row]["grasp_sent"])])
                    pose = obj.pose.raw_pose[0].cpu().numpy().astype(np.float64)
                    comps = oracle_components(task, obj.per_scene_id[:1].reshape(1, 1).cpu())[0, 0].numpy()
                    w = comps[[5, 4, 3]].astype(np.float64)
                    body[row] = pose
                    velocity[row] = np.concatenate([comps[:3] + np.cross(w, pose[:3]), w])
        finally:
            env.close()
    return SampleStates(env_ids=[lab["env_id"] for lab in labels],
                        phase=np.array([lab["phase"] for lab in labels]),
                        tcp=np.stack([lab["proprio_history"][-1, :7] for lab in labels]).astype(np.float64),
                        tcp_previous=np.stack([lab["tcp_previous"][:7] for lab in labels]).astype(np.float64),
                        last_open=np.array([lab["last_gripper_open"] for lab in labels]),
                        body=body, body_velocity=velocity)


def _rotation(q: np.ndarray) -> Rotation:
    """Rotations of wxyz quaternions [..., 4], flattened."""
    return Rotation.from_quat(np.roll(np.asarray(q, dtype=np.float64).reshape(-1, 4), -1, axis=-1))


def _wxyz(rotation: Rotation, shape: tuple[int, ...]) -> np.ndarray:
    return np.roll(rotation.as_quat(), 1, axis=-1).reshape(*shape, 4)


def _product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b of wxyz quaternions [..., 4] (same shape)."""
    return _wxyz(_rotation(a) * _rotation(b), a.shape[:-1])


def _relative(body_q: np.ndarray, q: np.ndarray) -> np.ndarray:
    """body^-1 * q of wxyz quaternions [..., 4]."""
    return _wxyz(_rotation(body_q).inv() * _rotation(q), q.shape[:-1])


def quaternion_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angles (rad) between the rotations of wxyz quaternions a and b [..., 4] (normalised here)."""
    dot = np.abs((a * b).sum(-1)) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return 2 * np.arccos(np.clip(dot, 0.0, 1.0))


def _turned(q: np.ndarray, rotvec: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Quaternions [N, 4] turned ``times`` [N, J] times by world-frame rotation vectors [N, 3]:
    [N, J, 4]."""
    n, j = times.shape
    turns = Rotation.from_rotvec((rotvec[:, None, :] * times[..., None]).reshape(-1, 3))
    return _wxyz(turns * _rotation(np.repeat(q, j, axis=0)), (n, j))


def _moved_body(states: SampleStates, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The phase's body moved on ``offsets`` [N, J] steps by its velocity: p [N, J, 3], q [N, J, 4]."""
    seconds = offsets * STEP_SECONDS
    p = states.body[:, None, :3] + states.body_velocity[:, None, :3] * seconds[..., None]
    return p, _turned(states.body[:, 3:], states.body_velocity[:, 3:], seconds)


def _mean_quaternion(q: np.ndarray) -> np.ndarray:
    """[M, 4] -> [4]: the mean of the quaternions sign-aligned to the first, normalised."""
    aligned = q * np.where((q @ q[0]) < 0, -1.0, 1.0)[:, None]
    mean = aligned.mean(0)
    return mean / max(np.linalg.norm(mean), 1e-12)


class ReferencePredictors:
    """The references fitted on train samples: :meth:`predict` gives every one's waypoints."""

    def __init__(self, states: SampleStates, waypoints: np.ndarray, offsets: np.ndarray):
        """``waypoints`` [N, J, 8] and ``offsets`` [N, J] of the train samples of ``states``."""
        p_now, q_now = states.body[:, None, :3], np.broadcast_to(states.body[:, None, 3:], waypoints[..., 3:7].shape)
        p_moved, q_moved = _moved_body(states, offsets)
        self.tables: dict[tuple[str, int], dict[str, np.ndarray]] = {}
        keys = [(task_name(e), int(ph)) for e, ph in zip(states.env_ids, states.phase)]
        for key in sorted(set(keys)) + sorted({(k[0], -1) for k in keys}):  # phase -1: the task's fallback
            rows = np.array([i for i, k in enumerate(keys) if k[0] == key[0] and (key[1] < 0 or k[1] == key[1])])
            wp = waypoints[rows]
            self.tables[key] = dict(
                position=wp[..., :3].mean(0),
                rotation=np.stack([_mean_quaternion(wp[:, j, 3:7]) for j in range(wp.shape[1])]),
                openness=(wp[..., 7].mean(0) >= 0.5).astype(np.float64),
                offset=(wp[..., :3] - p_now[rows]).mean(0),
                turn=np.stack([_mean_quaternion(_relative(q_now[rows, j], wp[:, j, 3:7])) for j in range(wp.shape[1])]),
                moved_offset=(wp[..., :3] - p_moved[rows]).mean(0),
                moved_turn=np.stack([_mean_quaternion(_relative(q_moved[rows, j], wp[:, j, 3:7]))
                                     for j in range(wp.shape[1])]))
            table = self.tables[key]
            world = quaternion_angles(np.broadcast_to(table["rotation"], wp[..., 3:7].shape), wp[..., 3:7]).mean()
            for turn, body_q in (("turn", q_now[rows]), ("moved_turn", q_moved[rows])):
                in_body = quaternion_angles(_product(body_q, np.broadcast_to(table[turn], wp[..., 3:7].shape)), wp[..., 3:7]).mean()
                table[f"{turn}_in_body"] = bool(in_body < world)

    def _rotations(self, tables: list[dict], turn: str, body_q: np.ndarray) -> np.ndarray:
        """[N, J, 4]: per sample, its table's ``turn`` composed with ``body_q`` [N, J, 4] where
        that fitted the train samples better, else the table's world-frame mean rotation."""
        j = body_q.shape[1]
        in_body = _product(body_q, np.stack([t[turn][:j] for t in tables]))
        world = np.stack([t["rotation"][:j] for t in tables])
        return np.where(np.array([t[f"{turn}_in_body"] for t in tables])[:, None, None], in_body, world)

    def _table(self, env_id: str, phase: int) -> dict[str, np.ndarray]:
        key = (task_name(env_id), int(phase))
        if key not in self.tables:
            key = (key[0], -1)
        if key not in self.tables:
            raise ValueError(f"no train samples of {env_id!r} to fit the reference predictors on")
        return self.tables[key]

    def predict(self, states: SampleStates, offsets: np.ndarray) -> dict[str, np.ndarray]:
        """Each reference's waypoints [N, J, 8] for samples ``states`` at label ``offsets`` [N, J]."""
        n, j = offsets.shape
        tables = [self._table(e, ph) for e, ph in zip(states.env_ids, states.phase)]
        stack = lambda key: np.stack([t[key][:j] for t in tables])  # noqa: E731
        last_open = np.broadcast_to(states.last_open[:, None].astype(np.float64), (n, j))
        out = {}
        hold_q = np.broadcast_to(states.tcp[:, None, 3:], (n, j, 4))
        out["hold"] = np.concatenate([np.broadcast_to(states.tcp[:, None, :3], (n, j, 3)), hold_q,
                                      last_open[..., None]], axis=-1)
        step_turn = (_rotation(states.tcp[:, 3:]) * _rotation(states.tcp_previous[:, 3:]).inv()).as_rotvec()
        velocity_p = states.tcp[:, None, :3] + (states.tcp[:, :3] - states.tcp_previous[:, :3])[:, None] * offsets[..., None]
        out["tcp_velocity"] = np.concatenate([velocity_p, _turned(states.tcp[:, 3:], step_turn, offsets.astype(np.float64)),
                                              last_open[..., None]], axis=-1)
        openness = stack("openness")[..., None]
        out["mean"] = np.concatenate([stack("position"), stack("rotation"), openness], axis=-1)
        body_q = np.broadcast_to(states.body[:, None, 3:], (n, j, 4))
        out["target_offset"] = np.concatenate([
            states.body[:, None, :3] + stack("offset"), self._rotations(tables, "turn", body_q), openness], axis=-1)
        p_moved, q_moved = _moved_body(states, offsets)
        out["target_velocity"] = np.concatenate([
            p_moved + stack("moved_offset"), self._rotations(tables, "moved_turn", q_moved), openness], axis=-1)
        return out
