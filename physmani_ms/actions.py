"""Timed actions: what a policy returns at a query, what the closed loop (``eval/closed_loop.py``)
executes on time, and what the demo dataset's labels hold (``data/dataset.py``).

Conventions (the one place they are stated; the loop, the policies and the labels follow them):
- **Steps.** "Step s" is the s-th ``env.step`` of an episode: its action takes the env from
  ``s - 1`` to ``s`` steps taken. A query "at step t" sees the observation after ``t`` steps
  (``t = 0`` is the reset) and is answered before the action of step ``t + 1``.
- **Offsets.** A waypoint's ``offset`` k >= 1 counts from its query's step: it belongs to step
  ``t + k``, i.e. it is the command of that env step. One control step is 50 ms of sim time.
- **Poses** are world-frame poses of the Panda's TCP link ``panda_hand_tcp`` [7]: p xyz in
  metres, then the quaternion q in wxyz order.
- **Gripper**: ``gripper_open`` True is ManiSkill's normalised +1 (open), False is -1 (closed).
- **Protocols** (:data:`ACTIONS`):
  - ``chunk``: J waypoints at offsets 1 ... J, one per control step. A waypoint is the
    *commanded* TCP target of its step, the forward kinematics of the ``pd_joint_pos`` target sent
    then (not the achieved pose, which trails it by about 2 steps through the joint PD).
  - ``keypose``: one waypoint, the next keypose, at the offset of the step it is to be reached
    (the paper's protocol, made timed); its gripper command applies from its arrival on.
- **Proprioception** at a query at step t: the TCP pose and finger opening (m) after the steps
  :func:`proprio_rows` names, oldest first, in the closed loop and the dataset alike.
- A command queried at step t arrives at ``t + L`` for a latency of L steps: its waypoints of
  steps up to ``t + L`` are past, and the first one executed is that of step ``t + L + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ACTIONS = ("chunk", "keypose")
HISTORY = 3
"""Proprioception rows a policy gets at a query: steps t - 2q, t - q and t."""
DEFAULT_HORIZON = 16
"""J, the default chunk length: 800 ms, the 10-step query spacing plus up to 6 steps (300 ms, the
paper's largest latency)."""


@dataclass
class TimedAction:
    """One env's command: ``n`` waypoints, ``offsets`` [n] int (strictly increasing, >= 1),
    ``poses`` [n, 7] and ``gripper_open`` [n] bool (see the module docstring). No waypoints:
    the arm holds where it is."""

    offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    gripper_open: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self):
        self.offsets = np.asarray(self.offsets, dtype=np.int64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 7)
        self.gripper_open = np.asarray(self.gripper_open, dtype=bool).reshape(-1)
        n = len(self.offsets)
        if len(self.poses) != n or len(self.gripper_open) != n:
            raise ValueError(f"a timed action needs as many poses and gripper commands as offsets; got "
                             f"{n} offsets, {len(self.poses)} poses, {len(self.gripper_open)} gripper commands")
        if n and (self.offsets[0] < 1 or np.any(np.diff(self.offsets) <= 0)):
            raise ValueError(f"invalid waypoint offsets {self.offsets.tolist()}; allowed: strictly increasing ints >= 1")

    def __len__(self) -> int:
        return len(self.offsets)

    @classmethod
    def chunk(cls, poses: np.ndarray, gripper_open: np.ndarray) -> TimedAction:
        """A chunk of ``len(poses)`` waypoints at offsets 1, 2, ..."""
        return cls(np.arange(1, len(poses) + 1), poses, gripper_open)

    @classmethod
    def keypose(cls, pose: np.ndarray, gripper_open: bool, offset: int) -> TimedAction:
        """One keypose, to be reached at ``offset`` steps after the query."""
        return cls([offset], [pose], [gripper_open])


def check_action(action: str, horizon: int, query_every: int, latency_steps: int | None) -> None:
    """One-line ValueErrors for a protocol the loop cannot run: an unknown ``action``, or a
    chunk that ends before the next command can arrive (``horizon`` < ``query_every`` + the
    latency's steps; ``latency_steps`` None, a measured latency, is not checked here)."""
    if action not in ACTIONS:
        raise ValueError(f"invalid action {action!r}; allowed: {', '.join(ACTIONS)}")
    if horizon < 1:
        raise ValueError(f"invalid horizon {horizon}; allowed: an int >= 1")
    if action == "chunk" and latency_steps is not None and horizon < query_every + latency_steps:
        raise ValueError(f"invalid horizon {horizon} for query_every {query_every} and a latency of {latency_steps} "
                         f"steps; allowed: horizon >= {query_every + latency_steps}, so that a chunk lasts "
                         "until the next one arrives")


def proprio_rows(step: int, query_every: int, history: int = HISTORY) -> list[int]:
    """The steps of the proprioception history at a query at ``step``: t - (history - 1) q ...
    t - q, t for the query spacing q, clamped at the episode's start, oldest first."""
    return [max(0, step - k * query_every) for k in range(history - 1, -1, -1)]
