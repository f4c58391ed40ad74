"""The live dynamics sources of the future-aware module, per scene point or Gaussian: the six
basic velocity components of ``world_model/velocity_field.py``.

``world_model`` (:class:`WorldModelDynamics`): PhysMani's online world model over an episode's
stream, fitted on the reset frame and updated on every control step's frame, as in the closed
loop; its Gaussians' current centres and components are the features.

``oracle`` (:func:`oracle_components`): the simulator's truth in the world model's representation.

Per scene point p it gives the six basic velocity components ``V = [v_x, v_y, v_z, w_z, w_y,
w_x]`` of ``world_model/velocity_field.py``, whose rotations run through the world origin: w is
the angular velocity (rad/s) of the body the point belongs to, and the translation part is
v(p) - w x p (m/s), the same for every point of a rigid body: v_com - w x com.

Bodies are found by segmentation id (``task.segmentation_id_map``). The moving fixture's
carrier and the links fixed to it follow the exact motion law (``task.fixture_offset_at``,
``task.fixture_yaw_at``), since PhysX reports the driven links' velocities a few % low; every
other body uses its PhysX velocity at its centre of mass. Unknown ids (the background) and static
bodies are still.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from physmani_ms.tasks.base import RotatingPhysManiEnv
from physmani_ms.world_model.gaussians import RGBDFrame
from physmani_ms.world_model.config import WorldModelConfig
from physmani_ms.world_model.online import UpdateReport, WorldModel


def _components(v: np.ndarray, w: np.ndarray, point: np.ndarray) -> np.ndarray:
    """[6] components of the rigid motion with velocity ``v`` at ``point`` and angular velocity ``w``."""
    t = v - np.cross(w, point)
    return np.array([t[0], t[1], t[2], w[2], w[1], w[0]])


def _carried_links(task) -> set[str]:
    """Names of the fixture's links that move rigidly with its carrier (it and its descendants)."""
    carrier = task.fixture_carrier.name
    carried = set()
    for link in task.fixture.links:
        node = link
        while node is not None:
            if node.name == carrier:
                carried.add(link.name)
                break
            node = node.joint.parent_link if node.joint is not None else None
    return carried


def _law_components(task, env: int) -> np.ndarray:
    """The fixture carrier's components in env ``env`` now, from the closed-form law."""
    if isinstance(task, RotatingPhysManiEnv):
        rate = float(task.fixture_yaw_at(task.sim_time)[1][env])
        axis = task.fixture_center[env].cpu().numpy().astype(np.float64)
        return _components(np.zeros(3), np.array([0.0, 0.0, rate]), axis)  # the axis point is still
    velocity = task.fixture_offset_at(task.sim_time)[1][env].cpu().numpy().astype(np.float64)
    return _components(velocity, np.zeros(3), np.zeros(3))


def _body_components(obj, env: int) -> np.ndarray:
    body = obj._bodies[env]
    if not isinstance(body, (sapien.physx.PhysxRigidDynamicComponent, sapien.physx.PhysxArticulationLinkComponent)):
        return np.zeros(6)
    com = (body.entity.pose * body.cmass_local_pose).p
    return _components(np.asarray(body.linear_velocity, dtype=np.float64), np.asarray(body.angular_velocity, dtype=np.float64),
                       np.asarray(com, dtype=np.float64))


def oracle_components(task, segmentation: torch.Tensor) -> torch.Tensor:
    """[B, N] per-point segmentation ids (``PolicyObservation.segmentation`` flattened) of
    ``task``'s current state -> [B, N, 6] components (float32)."""
    carried = _carried_links(task)
    seg = segmentation.cpu().numpy()
    out = np.zeros(seg.shape + (6,), dtype=np.float32)
    for env in range(seg.shape[0]):
        for seg_id in np.unique(seg[env]):
            obj = task.segmentation_id_map.get(int(seg_id))
            if obj is None:
                continue
            comps = _law_components(task, env) if obj.name in carried else _body_components(obj, env)
            out[env][seg[env] == seg_id] = comps
    return torch.from_numpy(out)


def robot_link_poses(task, env_index: int = 0) -> dict[int, torch.Tensor]:
    """Env ``env_index``'s world pose [7] (``p xyz`` m, ``q wxyz``) of each of the robot's links, by
    segmentation id: what the world model takes as ``known_poses``."""
    return {int(link.per_scene_id[env_index]): link.pose.raw_pose[env_index].cpu() for link in task.agent.robot.links}


class WorldModelDynamics:
    """The ``world_model`` source over one episode: :meth:`observe` the frame of every control
    step from reset (step 0 fits the canonical Gaussians, each later step is one update at
    ``step * frame_dt`` s), then :meth:`features` at any step. With ``known_poses`` in the config,
    the robot's link poses come from ``task`` (the env's ``unwrapped``) at each frame."""

    def __init__(self, config: WorldModelConfig, device: str | torch.device | None = None):
        self.config = config
        self.device = device
        self.model: WorldModel | None = None

    def observe(self, frame: RGBDFrame, step: int, task=None, env_index: int = 0) -> UpdateReport | None:
        """``frame`` of control step ``step`` (of env ``env_index`` of ``task``, the state it shows)."""
        if self.config.known_poses and task is None:
            raise ValueError("a world model with known_poses=True needs the task whose robot's link poses it takes")
        known = robot_link_poses(task, env_index) if self.config.known_poses else None
        if step == 0:
            self.model = WorldModel(self.config, self.device)
            self.model.fit_canonical(frame, known)
            return None
        if self.model is None:
            raise ValueError(f"the world model's stream starts at step 0 (reset), not at step {step}")
        return self.model.update(frame, step * self.config.frame_dt, known)

    def features(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussians' centres [N, 3] (world m) and components [N, 6], float32 on the CPU."""
        means, components = self.model.velocity_components()
        return means.float().cpu(), components.float().cpu()
