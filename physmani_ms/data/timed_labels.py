"""The timed labels of a demo: at every step, what the expert commanded and where the arm was.

Steps follow ``physmani_ms/actions.py``: step s is the s-th ``env.step``, whose action is
``actions[s - 1]``; state ``s`` is the env after s steps (``env_states[s]``, 0 = the reset).

Group ``traj_i/timed`` of ``trajectory.h5`` (T actions per episode):
- ``waypoints`` [T, 7] float32: the commanded TCP target of step s at row ``s - 1``, the forward
  kinematics of its ``pd_joint_pos`` arm target (world p xyz m + q wxyz; ``panda_hand_tcp``);
- ``gripper_open`` [T] bool: the gripper command of step s at row ``s - 1`` (action > 0);
- ``proprio`` [T + 1, 8] float32: after s steps (row s), the achieved TCP pose, the forward
  kinematics of the recorded joint positions, and the finger opening (m, the sum of the two
  finger joints): what the policy's proprioception history reads.
A DAgger episode (``dagger.py``) has the attribute ``handover_step`` h on ``traj_i``: its actions
before step h + 1 are the policy's, so only its steps t >= h are labels (a sample at t reads
rows t ... t + J - 1, the commands of steps t + 1 ... t + J).
All come from the recorded actions and env states alone, so ``dataset-info --fix`` adds them to a
dataset collected before they existed.
"""

from __future__ import annotations

import h5py
import numpy as np

from physmani_ms.experts.planning import ArmPlanner

GROUP = "timed"
HANDOVER = "handover_step"
"""The attribute of a DAgger episode's ``traj_i`` group (and key of its JSON episode): the step
at which the expert took over from the policy."""
PANDA_QPOS = slice(13, 22)
"""The 9 joint positions in a Panda's recorded articulation state: root pose (7), root velocity
(6), qpos (9), qvel (9)."""


def has_timed_labels(traj: h5py.Group) -> bool:
    return GROUP in traj


def write_timed_labels(traj: h5py.Group, planner: ArmPlanner) -> None:
    """Compute and write ``traj``'s ``timed`` group (see the module docstring), replacing any."""
    actions = traj["actions"][:].astype(np.float64)
    qpos = traj["env_states/articulations/panda"][:, PANDA_QPOS].astype(np.float64)
    proprio = np.concatenate([planner.tcp_poses(qpos[:, :7]), (qpos[:, 7] + qpos[:, 8])[:, None]], axis=1)
    if GROUP in traj:
        del traj[GROUP]
    group = traj.create_group(GROUP)
    group.create_dataset("waypoints", data=planner.tcp_poses(actions[:, :7]).astype(np.float32))
    group.create_dataset("gripper_open", data=actions[:, 7] > 0)
    group.create_dataset("proprio", data=proprio.astype(np.float32))
