from typing import Any

import sapien
import torch

from physmani_ms.tasks.base import PhysManiEnv, register_speed_variants
from physmani_ms.tasks.shapes import Q_X_TO_Z, add_box, add_z_cylinder


@register_speed_variants("PushButton", max_episode_steps=150)
class PushButtonEnv(PhysManiEnv):
    """**Task Description:**
    Press the red button of a button box that moves across the table. The cap is a
    spring-loaded prismatic joint on the moving box: it counts as pressed once pushed down by
    ``press_depth`` (1 cm of its 1.5 cm travel), and springs back when released.

    **Randomizations:**
    - the button box's motion centre is uniform in x in [0.0, 0.1] m, y in [-0.1, 0.1] m
    - motion pattern: linear back-and-forth (random heading in [0, 2pi), trapezoidal speed
      profile, 2 m/s^2 turnarounds) or circular (random start angle), each with probability 1/2;
      direction +-1 and start phase uniform over one period
    - amplitude (half-stroke or radius) in [0.08, 0.15] m; speed in [0.06, 0.12] m/s times
      ``speed_scale`` (1 for normal, 2.5 for High: [0.15, 0.30] m/s)

    **Success Conditions:**
    - the button cap is pressed down by at least ``press_depth`` (0.01 m)
    """

    box_half_size = (0.05, 0.05, 0.015)
    cap_radius = 0.03
    cap_half_height = 0.012
    cap_travel = 0.015
    press_depth = 0.01
    cap_spring = (300.0, 5.0)  # N/m, N s/m
    cap_preload = 0.005  # m the spring target sits above the upper limit
    amplitude_range = (0.08, 0.15)
    fixture_center_range = ((0.0, 0.1), (-0.1, 0.1))
    max_dense_reward = 3.0

    def _build_fixture_carrier(self, builder, carrier):
        hz = self.box_half_size[2]
        add_box(carrier, self.box_half_size, sapien.Pose(p=[0, 0, hz]), color=[0.2, 0.2, 0.22, 1])
        cap = builder.create_link_builder(carrier)
        cap.set_name("button_cap")
        cap.set_joint_name("button_joint")
        # Prismatic joints move along their frame's x axis; turn it to point up (+z).
        cap.set_joint_properties(
            "prismatic", limits=[[-self.cap_travel, 0.0]],
            pose_in_parent=sapien.Pose(p=[0, 0, 2 * hz], q=Q_X_TO_Z),
            pose_in_child=sapien.Pose(q=Q_X_TO_Z),
        )
        add_z_cylinder(cap, self.cap_radius, self.cap_half_height, [0, 0, self.cap_half_height],
                       color=[0.9, 0.05, 0.05, 1])

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.button = self.fixture.links_map["button_cap"]
        self.button_joint = self.fixture.joints_map["button_joint"]
        self.button_joint.set_drive_properties(*self.cap_spring)
        active = [j.name for j in self.fixture.get_active_joints()]
        self._button_qpos_index = active.index("button_joint")
        self.moving_target = self.button

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        self.fixture.set_joint_drive_targets(
            torch.full((b, 1), self.cap_preload, device=self.device), joints=[self.button_joint]
        )

    @property
    def button_depression(self) -> torch.Tensor:
        """[B] metres the cap is pushed below its rest position (>= 0)."""
        return -self.fixture.get_qpos()[:, self._button_qpos_index]

    def button_top(self) -> torch.Tensor:
        """[B, 3] world position of the centre of the cap's top face."""
        top = self.button.pose.p.clone()
        top[:, 2] += 2 * self.cap_half_height
        return top

    def evaluate(self):
        depth = self.button_depression
        return dict(success=depth >= self.press_depth, button_depression=depth)

    def _get_task_state_obs(self, info: dict):
        return dict(button_depression=info["button_depression"],
                    tcp_to_button_pos=self.button_top() - self.agent.tcp_pose.p)

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        reach = 1 - torch.tanh(5 * torch.linalg.norm(self.button_top() - self.agent.tcp_pose.p, dim=-1))
        press = (info["button_depression"] / self.press_depth).clamp(0.0, 1.0)
        reward = reach + press
        reward[info["success"]] = self.max_dense_reward
        return reward
