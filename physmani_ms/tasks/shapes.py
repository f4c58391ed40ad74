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
import torch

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


def _quat_x_to(direction) -> list[float]:
    """wxyz quaternion of the shortest rotation taking the x axis onto ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(x, d))
    if c < -1 + 1e-9:
        return [0.0, 0.0, 0.0, 1.0]  # half turn about z
    axis = np.cross(x, d)
    q = np.array([1 + c, *axis])
    return list(q / np.linalg.norm(q))


def add_capsule_between(builder, p0, p1, radius: float, color, physx_material=None) -> None:
    """A capsule whose centre line runs from ``p0`` to ``p1``."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    pose = sapien.Pose(p=list((p0 + p1) / 2), q=_quat_x_to(p1 - p0))
    half = float(np.linalg.norm(p1 - p0) / 2)
    builder.add_capsule_collision(pose, radius=radius, half_length=half, material=physx_material)
    builder.add_capsule_visual(pose, radius=radius, half_length=half, material=_material(color))


def add_polyline(builder, points, radius: float, color, closed: bool = False) -> None:
    """Capsules of ``radius`` along consecutive ``points`` (a wire, a hook, a handle)."""
    pts = list(points) + ([points[0]] if closed else [])
    for a, b in zip(pts[:-1], pts[1:]):
        add_capsule_between(builder, a, b, radius, color)


def circle_points(center, radius: float, segments: int, normal: str = "z",
                  start: float = 0.0, stop: float = 2 * np.pi, endpoint: bool = False) -> list[np.ndarray]:
    """Points on a circle (or arc from ``start`` to ``stop`` rad) around ``center`` in the plane
    normal to axis ``normal`` ("z": xy-plane from +x toward +y; "y": xz-plane from +x toward +z;
    "x": yz-plane from +y toward +z)."""
    angles = np.linspace(start, stop, segments + int(endpoint), endpoint=endpoint)
    u, v = {"z": (0, 1), "y": (0, 2), "x": (1, 2)}[normal]
    pts = []
    for a in angles:
        p = np.array(center, dtype=float)
        p[u] += radius * np.cos(a)
        p[v] += radius * np.sin(a)
        pts.append(p)
    return pts


def add_ring(builder, center, radius: float, tube_radius: float, color, segments: int = 16,
             normal: str = "z") -> None:
    """A torus approximated by ``segments`` capsules on a circle of ``radius`` (centre line)
    around ``center``, normal to axis ``normal``; the clear hole has radius ``radius - tube_radius``
    (minus the chords' sag, ``radius * (1 - cos(pi / segments))``)."""
    add_polyline(builder, circle_points(center, radius, segments, normal), tube_radius, color, closed=True)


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


def segment_distance(p0, p1, q0, q1, eps: float = 1e-9):
    """Batched closest distance between segments p0-p1 and q0-q1 (torch tensors [..., 3]).

    Two capsules touch iff this distance between their centre lines is at most the sum of their
    radii, so it is an exact contact test for the capsule-built shapes here.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    denom = a * e - b * b
    s = torch.where(denom > eps, ((b * f - c * e) / denom.clamp_min(eps)).clamp(0, 1), torch.zeros_like(a))
    t = (b * s + f) / e.clamp_min(eps)
    s = torch.where(t < 0, (-c / a.clamp_min(eps)).clamp(0, 1), torch.where(t > 1, ((b - c) / a.clamp_min(eps)).clamp(0, 1), s))
    t = t.clamp(0, 1)
    return torch.linalg.norm(p0 + d1 * s[..., None] - (q0 + d2 * t[..., None]), dim=-1)
