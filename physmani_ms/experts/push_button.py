"""Expert for Push Button: close the fingers, intercept the moving box above its cap, and
press down while tracking it."""

from __future__ import annotations

from physmani_ms.experts.base import CLOSED, Expert, Meeting, down_pose


class PushButtonExpert(Expert):
    env_names = ("PushButton",)
    hover = 0.06  # m above the cap's top to arrive at
    press_time = 0.5  # s from hover to the bottom of the press, tracking the box
    overshoot = 0.004  # m the press aims below the cap's full press depth

    def solve(self):
        task = self.task
        self.gripper = CLOSED  # a closed hand presses with both fingertips
        depth = task.press_depth + self.overshoot
        bottom = task.button_top()[0].cpu().numpy()
        bottom[2] -= depth
        press = self.on_carrier(down_pose(bottom))
        self.intercept(Meeting(press), self.hover + depth, then=self.press_time)
        self.descend_onto(press, self.hover + depth, self.press_time)
