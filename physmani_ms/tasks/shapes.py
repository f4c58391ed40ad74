"""Compound shapes built from convex primitives, each added as matching collision + visual.

Hoops, bins and baskets have holes, so their collision geometry is several convex parts arranged
around the hole (PhysX needs convex pieces for dynamic or articulated bodies). Every helper adds
the same primitives as collision and as visual shapes, so what is seen is what collides.

Conventions: metres; poses are in the frame of the link/actor being built (z up); SAPIEN's
capsules and cylinders lie along their local x axis, so the helpers rotate them as needed.
Colours are RGBA in [0, 1].
"""

from __future__ import annotations

import numpy as np
import sapien

# wxyz quaternion turning the local x axis onto +z (rotation of -90 deg about y).
Q_X_TO_Z = [np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0]


def _yaw(angle: float) -> list[float]:
    return [float(np.cos(angle / 2)), 0.0, 0.0, float(np.sin(angle / 2))]


def _material(color) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=list(color), roughness=0.6)


def add_box(builder, half_size, pose: sapien.Pose, color, physx_material=None) -> None:
    builder.add_box_collision(pose, half_size=list(half_size), material=physx_material)
    builder.add_box_visual(pose, half_size=list(half_size), material=_material(color))


def add_z_cylinder(builder, radius: float, half_height: float, center, color, physx_material=None) -> None:
    """A cylinder whose axis is the local z axis, centred at ``center``."""
    pose = sapien.Pose(p=list(center), q=Q_X_TO_Z)
    builder.add_cylinder_collision(pose, radius=radius, half_length=half_height, material=physx_material)
    builder.add_cylinder_visual(pose, radius=radius, half_length=half_height, material=_material(color))


def add_ring(builder, center, radius: float, tube_radius: float, color, segments: int = 16) -> None:
    """A horizontal torus approximated by ``segments`` capsules on a circle of ``radius``
    (centre line) around ``center``; the clear hole has radius ``radius - tube_radius``."""
    half_len = radius * np.tan(np.pi / segments)
    for k in range(segments):
        a = 2 * np.pi * (k + 0.5) / segments
        p = [center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), center[2]]
        pose = sapien.Pose(p=p, q=_yaw(a + np.pi / 2))
        builder.add_capsule_collision(pose, radius=tube_radius, half_length=half_len)
        builder.add_capsule_visual(pose, radius=tube_radius, half_length=half_len, material=_material(color))


def add_tube_wall(builder, center_bottom, radius: float, height: float, thickness: float, color,
                  segments: int = 16) -> None:
    """A vertical open tube of ``segments`` flat panels: inner radius ``radius``, from
    ``center_bottom`` up by ``height``."""
    r_mid = radius + thickness / 2
    half_w = (radius + thickness) * np.tan(np.pi / segments)
    for k in range(segments):
        a = 2 * np.pi * k / segments
        p = [center_bottom[0] + r_mid * np.cos(a), center_bottom[1] + r_mid * np.sin(a),
             center_bottom[2] + height / 2]
        add_box(builder, [thickness / 2, half_w, height / 2], sapien.Pose(p=p, q=_yaw(a)), color)


def add_open_box(builder, inner_half_size, height: float, wall: float, color, base_z: float = 0.0) -> None:
    """An open-topped box (floor + 4 walls) with the given inner half extents (x, y), total
    ``height`` and wall/floor thickness ``wall``; its floor's underside is at ``base_z``."""
    ix, iy = inner_half_size
    ox, oy = ix + wall, iy + wall
    add_box(builder, [ox, oy, wall / 2], sapien.Pose(p=[0, 0, base_z + wall / 2]), color)
    zc = base_z + wall + (height - wall) / 2
    hz = (height - wall) / 2
    add_box(builder, [wall / 2, oy, hz], sapien.Pose(p=[ox - wall / 2, 0, zc]), color)
    add_box(builder, [wall / 2, oy, hz], sapien.Pose(p=[-ox + wall / 2, 0, zc]), color)
    add_box(builder, [ix, wall / 2, hz], sapien.Pose(p=[0, oy - wall / 2, zc]), color)
    add_box(builder, [ix, wall / 2, hz], sapien.Pose(p=[0, -oy + wall / 2, zc]), color)
