"""The physics-principled 3D Gaussian world model (paper Sec. 3.2). So far: Gaussians and their
RGB-D initialisation, the rasteriser, the divergence-free velocity field ``f_vel`` and the RK2
integrator; the online model and its evaluation are to come."""

from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame
from physmani_ms.world_model.integrator import integrate, rk2_step
from physmani_ms.world_model.rasterizer import rasterize
from physmani_ms.world_model.velocity_field import VelocityField, VelocityFieldConfig, velocity, velocity_jacobian

__all__ = ["Gaussians", "RGBDFrame", "rasterize", "VelocityField", "VelocityFieldConfig", "velocity", "velocity_jacobian",
           "integrate", "rk2_step"]
