"""The physics-principled 3D Gaussian world model (paper Sec. 3.2); so far its rasteriser."""

from physmani_ms.world_model.rasterizer import rasterize

__all__ = ["rasterize"]
