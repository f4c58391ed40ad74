"""The physics-principled 3D Gaussian world model (paper Sec. 3.2): Gaussians and their RGB-D
initialisation, the rasteriser, the divergence-free velocity field ``f_vel``, the RK2 integrator
and the online model (:class:`WorldModel`) with its config. Its evaluation is
:mod:`physmani_ms.world_model_eval`, which this package never imports."""

from physmani_ms.world_model.config import PRESETS, WorldModelConfig, world_model_config
from physmani_ms.world_model.forecast import Forecast
from physmani_ms.world_model.gaussians import Gaussians, RGBDFrame
from physmani_ms.world_model.integrator import integrate, rk2_step
from physmani_ms.world_model.online import UpdateReport, WorldModel
from physmani_ms.world_model.rasterizer import Render, rasterize, render
from physmani_ms.world_model.velocity_field import VelocityField, VelocityFieldConfig, velocity, velocity_jacobian

__all__ = ["Gaussians", "RGBDFrame", "rasterize", "render", "Render", "VelocityField", "VelocityFieldConfig", "velocity",
           "velocity_jacobian", "integrate", "rk2_step", "WorldModel", "WorldModelConfig", "PRESETS", "world_model_config",
           "Forecast", "UpdateReport"]
