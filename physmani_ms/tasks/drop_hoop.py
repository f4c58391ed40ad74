import colorsys
from typing import Any

import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.structs.pose import Pose

from physmani_ms.tasks.base import PhysManiEnv, register_speed_variants, uniform_xyz
from physmani_ms.tasks.shapes import add_box, add_ring, add_tube_wall, add_z_cylinder

HOOP_ORANGE = [1.0, 0.35, 0.0, 1.0]
NET_WHITE = [0.92, 0.92, 0.92, 1.0]
BOARD_WHITE = [0.97, 0.97, 0.97, 1.0]
BALL_ORANGE = [0.85, 0.33, 0.1, 1.0]

VARIANTS = ("color", "shape", "motion")
"""The paper's generalisation sets (Appendix, "Generalization"), one attribute each."""
UNSEEN_HUE_RANGE = (60.0, 330.0)  # degrees; the training ball is orange (hue 15)
UNSEEN_SATURATION_RANGE = (0.6, 1.0)
UNSEEN_VALUE_RANGE = (0.6, 1.0)
UNSEEN_SPEED_RANGE = (0.12, 0.15)  # m/s (x speed_scale), above the training range
UNSEEN_AMPLITUDE_RANGE = (0.12, 0.15)  # m, above the training range


def unseen_colors(b: int) -> torch.Tensor:
    """[b, 4] RGBA colours with hue, saturation and value uniform in the ``UNSEEN_*`` ranges."""
    hsv = torch.stack([torch.empty(b).uniform_(*UNSEEN_HUE_RANGE) / 360, torch.empty(b).uniform_(*UNSEEN_SATURATION_RANGE),
                       torch.empty(b).uniform_(*UNSEEN_VALUE_RANGE)], dim=1)
    return torch.tensor([[*colorsys.hsv_to_rgb(*row), 1.0] for row in hsv.tolist()])


@register_speed_variants("DropHoop", max_episode_steps=200)
class DropHoopEnv(PhysManiEnv):
    """**Task Description:**
    Pick up the ball lying on the table and drop it into the hoop of a basketball stand that moves
    across the table. The hoop (a ring of 16 capsules, clear radius 0.055 m, at 0.25 m height)
    has a closed net basket below it, so a ball dropped through it stays in and is carried along.

    **Randomizations:**
    - the stand's motion centre is uniform in x in [0.12, 0.18] m, y in [-0.05, 0.05] m
    - motion pattern: linear back-and-forth (random heading in [0, 2pi), trapezoidal speed
      profile, 2 m/s^2 turnarounds) or circular (random start angle), each with probability 1/2;
      direction +-1 and start phase uniform over one period
    - amplitude (half-stroke or radius) in [0.06, 0.12] m; speed in [0.06, 0.12] m/s times
      ``speed_scale`` (1 for normal, 2.5 for High: [0.15, 0.30] m/s)
    - the ball's xy position is uniform in x in [-0.26, -0.18] m, y in [-0.15, 0.15] m

    Generalisation sets (``variant=``, the paper's Appendix): one attribute changed, drawn after
    the rest, so that a seed gives the same scene otherwise:
    - ``"color"``: the ball's colour is drawn from unseen ones: hue in [60, 330] deg, saturation
      and value in [0.6, 1] (the training ball is orange);
    - ``"shape"``: a cube of side 2 x ``ball_radius`` (0.05 m, yaw 0) replaces the ball;
    - ``"motion"``: speed in [0.12, 0.15] m/s (times ``speed_scale``) and amplitude in
      [0.12, 0.15] m, above the training ranges.

    **Success Conditions:**
    - the ball's centre is inside the basket (within the hoop's clear radius, between the basket
      floor and the hoop) and the robot is not grasping it
    """

    ball_radius = 0.025
    hoop_height = 0.25  # m above the carrier's bottom (the table)
    hoop_radius = 0.061  # centre line of the ring
    hoop_tube = 0.006
    basket_depth = 0.09
    amplitude_range = (0.06, 0.12)
    fixture_center_range = ((0.12, 0.18), (-0.05, 0.05))
    ball_region = ((-0.26, -0.18), (-0.15, 0.15))
    max_dense_reward = 4.0

    def __init__(self, *args, variant: str | None = None, **kwargs):
        if variant is not None and variant not in VARIANTS:
            raise ValueError(f"invalid variant {variant!r}; allowed: {', '.join(VARIANTS)} or None")
        self.variant = variant
        if variant == "motion":
            self.speed_range, self.amplitude_range = UNSEEN_SPEED_RANGE, UNSEEN_AMPLITUDE_RANGE
        super().__init__(*args, **kwargs)

    @property
    def hoop_clear_radius(self) -> float:
        return self.hoop_radius - self.hoop_tube

    def _build_fixture_carrier(self, builder, carrier):
        h, r = self.hoop_height, self.hoop_radius
        add_z_cylinder(carrier, 0.09, 0.005, [0.06, 0, 0.005], color=[0.25, 0.25, 0.28, 1])  # foot
        add_box(carrier, [0.01, 0.01, (h + 0.05) / 2], sapien.Pose(p=[0.13, 0, (h + 0.05) / 2]),
                color=[0.3, 0.3, 0.32, 1])  # post
        add_box(carrier, [0.005, 0.1, 0.07], sapien.Pose(p=[r + 0.03, 0, h + 0.05]), color=BOARD_WHITE)
        add_box(carrier, [0.015, 0.01, 0.004], sapien.Pose(p=[r + 0.012, 0, h]), color=HOOP_ORANGE)
        add_ring(carrier, [0, 0, h], r, self.hoop_tube, color=HOOP_ORANGE)
        floor_z = h - self.basket_depth
        add_tube_wall(carrier, [0, 0, floor_z], r - self.hoop_tube, self.basket_depth - self.hoop_tube,
                      0.004, color=NET_WHITE)
        add_z_cylinder(carrier, r, 0.003, [0, 0, floor_z], color=NET_WHITE)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        start = sapien.Pose(p=[-0.2, 0, self.ball_radius])
        if self.variant == "shape":
            self.ball = actors.build_cube(self.scene, half_size=self.ball_radius, color=BALL_ORANGE, name="ball",
                                          initial_pose=start)
        elif self.variant == "color":
            self.ball = self.build_recolorable(
                lambda i: actors.build_sphere(self.scene, radius=self.ball_radius, color=BALL_ORANGE,
                                              name=f"ball_{i}", scene_idxs=[i], initial_pose=start),
                name="ball",
            )
        else:
            self.ball = actors.build_sphere(self.scene, radius=self.ball_radius, color=BALL_ORANGE, name="ball",
                                            initial_pose=start)
        self.hoop = self.fixture_carrier
        self.moving_target = self.hoop

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            b = len(env_idx)
            self.ball.set_pose(Pose.create_from_pq(uniform_xyz(b, self.ball_region, self.ball_radius)))
            if self.variant == "color":
                self.recolor(self.ball, env_idx, unseen_colors(b))

    def hoop_center(self) -> torch.Tensor:
        """[B, 3] world position of the hoop's centre (the ring's centre)."""
        return self.hoop.pose.p + torch.tensor([0.0, 0.0, self.hoop_height], device=self.device)

    def evaluate(self):
        local = self.ball.pose.p - self.hoop.pose.p
        radial = torch.linalg.norm(local[:, :2], dim=-1)
        floor_z = self.hoop_height - self.basket_depth
        in_basket = (radial < self.hoop_clear_radius) & (local[:, 2] > floor_z) & (local[:, 2] < self.hoop_height)
        is_grasped = self.agent.is_grasping(self.ball)
        return dict(success=in_basket & ~is_grasped, in_basket=in_basket, is_grasped=is_grasped)

    def _get_task_state_obs(self, info: dict):
        return dict(
            is_grasped=info["is_grasped"],
            ball_pose=self.ball.pose.raw_pose,
            ball_to_hoop_pos=self.hoop_center() - self.ball.pose.p,
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        above_hoop = self.hoop_center() + torch.tensor([0.0, 0.0, 0.08], device=self.device)
        return self._pick_and_deliver_reward(self.ball.pose.p, above_hoop, info)
