"""Motion generation for the Panda experts: RRT-Connect (OMPL through mplib), screw motions,
TOPP-RA time-parameterisation under explicit joint limits, and Jacobian IK for tracking.

Conventions
- Poses are ``sapien.Pose`` in the world frame (metres, wxyz quaternions) of the panda's TCP
  link ``panda_hand_tcp``; the planner converts them to the robot's base frame itself.
- Joint vectors are the 7 arm joints (radians); mplib's 9-vector (arm + 2 fingers) is padded
  and cut here, so callers never see it.
- Paths are sampled at the env's control period (50 ms): row ``k`` is the ``pd_joint_pos``
  target of the k-th control step after the path starts.
- Time-parameterisation is mplib's TOPP (TOPP-RA via ``toppra``) under the limits below.
- Every planning call is bounded in time (``planning_time`` seconds of OMPL search, a fixed
  number of IK restarts), and a failure returns ``None``: it never raises and never hangs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mplib
import numpy as np
import sapien

from mani_skill.envs.sapien_env import BaseEnv

# Franka Emika Panda joint limits (datasheet, "Robot and interface specifications"), rad/s and
# rad/s^2, and the fraction of them the experts plan under. These are the only limits the
# experts use: TOPP-RA retimes every RRT and screw path under them.
PANDA_MAX_JOINT_VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
PANDA_MAX_JOINT_ACCELERATION = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
VELOCITY_FRACTION = 0.9
ACCELERATION_FRACTION = 0.5
JOINT_VELOCITY_LIMITS = VELOCITY_FRACTION * PANDA_MAX_JOINT_VELOCITY
JOINT_ACCELERATION_LIMITS = ACCELERATION_FRACTION * PANDA_MAX_JOINT_ACCELERATION

TCP_LINK = "panda_hand_tcp"
TOPP_FAILURE = "Fail to parameterize path"  # mplib 0.1.1's RuntimeError when TOPP-RA finds no parameterisation
logging.getLogger("toppra").setLevel(logging.ERROR)  # a failed parameterisation is handled: it is a None path
_REST = np.array([0.0, -0.45, 0.0, -2.4, 0.0, 1.95, np.pi / 4])  # the tasks' start pose
IK_SEEDS = tuple(_REST + np.array(d) for d in (
    [0, 0, 0, 0, 0, 0, 0], [0, 0.6, 0, 0.6, 0, 0, 0], [0.8, 0, 0, 0, 0, 0, 0], [-0.8, 0, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0, np.pi / 2], [0, 0, 0, 0, 0, 0, -np.pi / 2], [0, 0.6, 0, 0.6, 0, -0.6, 0],
))
"""Fixed starting points for IK goals, tried after the current configuration."""
ARM_DOF = 7
# Control steps by which the arm's joints lag the pd_joint_pos targets sent: the joints after a
# step are nearest the target sent 1.5 steps before (3.5-3.8 mrad off in the mean, against
# 17-20 mrad for the target of the step itself; benchmarks/joint_lag.py, Pick Cube and Place Cup).
JOINT_DELAY = 1.5
TABLE_POINT_RADIUS = 0.01  # m, of each point of the table's collision cloud


@dataclass
class JointPath:
    """A time-parameterised joint path: ``positions`` [n, 7] rad, one row per control step."""

    positions: np.ndarray

    @property
    def num_steps(self) -> int:
        return len(self.positions)

    def slowed(self, factor: float) -> JointPath:
        """The same path taken ``factor`` (>= 1) times slower: rows resampled linearly, so joint
        velocities fall by ``factor`` and accelerations by its square."""
        return self.resampled(int(round((self.num_steps - 1) * factor)) + 1)

    def resampled(self, num_steps: int) -> JointPath:
        """The same path in ``num_steps`` rows (linear in time between its rows), from its first
        row to its last: ``num_steps`` above :attr:`num_steps` takes it slower."""
        steps = np.linspace(0.0, self.num_steps - 1, num_steps)
        rows = np.arange(self.num_steps)
        return JointPath(np.stack([np.interp(steps, rows, joint) for joint in self.positions.T], axis=1))


class ArmPlanner:
    """mplib planner of one env's Panda, with the table top as a collision point cloud."""

    def __init__(self, env: BaseEnv, planning_time: float = 1.0, table_clearance: float = 0.005):
        self.env = env
        self.dt = env.control_timestep
        self.planning_time = planning_time
        robot = env.agent.robot
        self.planner = mplib.Planner(
            urdf=env.agent.urdf_path,
            srdf=env.agent.urdf_path.replace(".urdf", ".srdf"),
            user_link_names=[link.get_name() for link in robot.get_links()],
            user_joint_names=[joint.get_name() for joint in robot.get_active_joints()],
            move_group=TCP_LINK,
            joint_vel_limits=JOINT_VELOCITY_LIMITS,
            joint_acc_limits=JOINT_ACCELERATION_LIMITS,
        )
        base = robot.pose.raw_pose[0].cpu().numpy()
        self.planner.set_base_pose(base)
        self.base = sapien.Pose(p=base[:3], q=base[3:])
        self._tcp_index = self.planner.link_name_2_idx[TCP_LINK]
        # The table top (z = 0) as a sheet of points around the workspace, less the robot's foot.
        xs, ys = np.meshgrid(np.linspace(-0.9, 0.5, 57), np.linspace(-0.6, 0.6, 49))
        table = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, -table_clearance)], axis=1)
        foot = np.linalg.norm(table[:, :2] - base[None, :2], axis=1) < 0.2
        self.table = table[~foot]
        self.planner.update_point_cloud(self.table, radius=TABLE_POINT_RADIUS)

    # ------------------------------------------------------------------ kinematics
    def _full(self, arm_qpos: np.ndarray) -> np.ndarray:
        return np.concatenate([arm_qpos, [0.04, 0.04]])

    def _goal(self, pose: sapien.Pose) -> np.ndarray:
        local = self.base.inv() * pose
        return np.concatenate([local.p, local.q]).astype(np.float64)

    def tcp_pose(self, arm_qpos: np.ndarray) -> sapien.Pose:
        """Forward kinematics: the TCP's world pose at joint positions ``arm_qpos`` [7]."""
        self.planner.pinocchio_model.compute_forward_kinematics(self._full(arm_qpos))
        return self._world_pose(self._tcp_index)

    def _world_pose(self, index: int) -> sapien.Pose:
        """The world pose of mplib's link ``index`` at the last forward kinematics computed."""
        local = self.planner.pinocchio_model.get_link_pose(index)
        return self.base * sapien.Pose(p=local[:3], q=local[3:])

    def link_poses(self, qpos: np.ndarray) -> dict[int, np.ndarray]:
        """Forward kinematics of every link at the robot's whole joint vector ``qpos`` [9] (arm
        and fingers, in ``robot.get_qpos()``'s order): segmentation id of each link -> its world
        pose [7] (p xyz, q wxyz). One step of the robot's plan for ``WorldModel.predict``."""
        self.planner.pinocchio_model.compute_forward_kinematics(np.asarray(qpos, dtype=np.float64))
        poses = {}
        for link in self.env.agent.robot.get_links():
            pose = self._world_pose(self.planner.link_name_2_idx[link.get_name()])
            poses[int(link.per_scene_id[0])] = np.concatenate([pose.p, pose.q])
        return poses

    def planned_link_poses(self, qpos: np.ndarray, sent: np.ndarray, coming: np.ndarray,
                           delay: float = JOINT_DELAY) -> dict[int, np.ndarray]:
        """The robot's plan for ``WorldModel.predict(h, robot=...)``: segmentation id of each link
        -> its world poses [h + 1, 7] (p xyz, q wxyz) now, at joints ``qpos`` [9], and after each
        of the next h steps, in which the executor sends the arm targets ``coming`` [h, 7] after
        having sent ``sent`` [p, 7] (oldest first; the last is the step just taken). The arm's
        joints after a step are the target sent ``delay`` steps before (the joint PD's lag,
        ``JOINT_DELAY``), linear between two targets, and the first of ``sent`` before that; the
        fingers are held where they are."""
        qpos, sent, coming = (np.asarray(x, dtype=np.float64) for x in (qpos, sent, coming))
        targets = np.concatenate([sent.reshape(-1, ARM_DOF), coming.reshape(-1, ARM_DOF)])
        at = np.clip(len(sent) - 1 + np.arange(1, len(coming) + 1) - delay, 0, len(targets) - 1)
        low = np.floor(at).astype(int)
        high, part = np.minimum(low + 1, len(targets) - 1), (at - low)[:, None]
        arm = (1 - part) * targets[low] + part * targets[high]
        rows = [qpos] + [np.concatenate([joints, qpos[ARM_DOF:]]) for joints in arm]
        steps = [self.link_poses(row) for row in rows]
        return {link: np.stack([step[link] for step in steps]) for link in steps[0]}

    def tcp_poses(self, arm_qpos: np.ndarray) -> np.ndarray:
        """Forward kinematics of many joint vectors ``arm_qpos`` [n, 7]: TCP poses [n, 7]
        (world p xyz + q wxyz)."""
        poses = [self.tcp_pose(row) for row in np.asarray(arm_qpos, dtype=np.float64).reshape(-1, ARM_DOF)]
        return np.array([np.concatenate([pose.p, pose.q]) for pose in poses]).reshape(-1, 7)

    def ik(self, pose: sapien.Pose, seed: np.ndarray, tolerance: float = 2e-3) -> np.ndarray | None:
        """Joint positions [7] that put the TCP at ``pose``, found by damped-least-squares IK
        from ``seed`` (so consecutive targets give consecutive, smooth solutions); ``None`` if
        it does not converge to within ``tolerance`` (metres + radians) inside joint limits."""
        qpos, _, _ = self.planner.pinocchio_model.compute_IK_CLIK(
            self._tcp_index, self._goal(pose), self._full(seed), [], eps=1e-5, max_iter=1000
        )
        qpos = np.asarray(qpos)[:ARM_DOF]
        limits = self.planner.joint_limits[:ARM_DOF]
        if np.any(qpos < limits[:, 0]) or np.any(qpos > limits[:, 1]):
            return None
        reached = self.tcp_pose(qpos)
        error = np.linalg.norm(reached.p - pose.p) + angle_between(reached.q, pose.q)
        return qpos if error < tolerance else None

    def hits_table(self, arm_qpos: np.ndarray) -> bool:
        """Does the arm at ``arm_qpos`` [7] touch the table's collision cloud (the clearance the
        planner keeps from the table top)?"""
        return bool(self.planner.check_for_env_collision(qpos=self._full(arm_qpos), with_point_cloud=True))

    def clear_of(self, positions: np.ndarray, points_at, radius: float) -> bool:
        """Is the arm clear at every row ``k`` of ``positions`` [n, 7] of
        the moving obstacle whose world points at that row are ``points_at(k)`` [m, 3], each a
        sphere of ``radius`` (m)? (The collision cloud holds the obstacle during the check and
        the table again after it.) Each row is checked, and the midpoint from the row before."""
        try:
            for k, row in enumerate(positions):
                self.planner.update_point_cloud(np.asarray(points_at(k), dtype=np.float64), radius)
                for qpos in ((row, (row + positions[k - 1]) / 2) if k else (row,)):
                    if self.planner.check_for_env_collision(qpos=self._full(qpos), with_point_cloud=True):
                        return False
            return True
        finally:
            self.planner.update_point_cloud(self.table, radius=TABLE_POINT_RADIUS)

    # ------------------------------------------------------------------ planning
    def plan_rrt(self, pose: sapien.Pose, qpos: np.ndarray) -> JointPath | None:
        """Collision-aware RRT-Connect path to ``pose``, retimed by TOPP-RA; ``None`` on failure.
        The goal configuration is IK's from ``qpos``, else from the fixed ``IK_SEEDS`` in turn
        (not mplib's random restarts, which draw from a process-wide RNG and so would make an
        episode depend on what the process ran before)."""
        goal = next((g for g in (self.ik(pose, seed) for seed in [qpos, *IK_SEEDS]) if g is not None), None)
        if goal is None:
            return None
        return self._path(lambda: self.planner.plan_qpos_to_qpos(
            [self._full(goal)], self._full(qpos), time_step=self.dt,
            planning_time=self.planning_time, rrt_range=0.0, use_point_cloud=True,
        ))

    def plan_screw(self, pose: sapien.Pose, qpos: np.ndarray) -> JointPath | None:
        """Straight-line-and-rotation (screw) path of the TCP to ``pose``, retimed by TOPP-RA;
        ``None`` if it leaves the reachable set or collides."""
        return self._path(lambda: self.planner.plan_screw(self._goal(pose), self._full(qpos), time_step=self.dt,
                                                          wrt_world=False))

    def _path(self, plan) -> JointPath | None:
        """The path of mplib's ``plan()`` result, or ``None`` where it failed: a failed status,
        or TOPP-RA finding no time-parameterisation (mplib raises ``RuntimeError`` then)."""
        try:
            result = plan()
        except RuntimeError as err:
            if str(err) != TOPP_FAILURE:
                raise
            return None
        if result["status"] != "Success" or len(result["position"]) == 0:
            return None
        return JointPath(np.asarray(result["position"])[:, :ARM_DOF])


def angle_between(q1: np.ndarray, q2: np.ndarray) -> float:
    """Rotation angle (rad) between two wxyz unit quaternions."""
    return 2 * np.arccos(min(1.0, abs(float(np.dot(q1, q2)))))
