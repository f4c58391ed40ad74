"""The physics-principled 3D Gaussian world model (paper Sec. 3.2): Gaussians and their RGB-D
initialisation, the rasteriser, the divergence-free velocity field ``f_vel``, the RK2 integrator,
the online model (:class:`WorldModel`) and its FreeGave baseline, and the forecast evaluation."""

from physmani_ms.world_model.freegave import FreeGaveOnline
from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame
from physmani_ms.world_model.integrator import integrate, rk2_step
from physmani_ms.world_model.online import PRESETS, Forecast, UpdateReport, WorldModel, WorldModelConfig, preset
from physmani_ms.world_model.rasterizer import Render, rasterize, render
from physmani_ms.world_model.velocity_field import VelocityField, VelocityFieldConfig, velocity, velocity_jacobian

__all__ = ["Gaussians", "RGBDFrame", "rasterize", "render", "Render", "VelocityField", "VelocityFieldConfig", "velocity",
           "velocity_jacobian", "integrate", "rk2_step", "WorldModel", "WorldModelConfig", "PRESETS", "preset",
           "Forecast", "UpdateReport", "FreeGaveOnline"]
