"""The native CPU rasteriser behind ``rasterize(..., backend="native")``: a C++ extension built
once with torch's own extension builder, wrapped in a ``torch.autograd.Function``.

It follows gsplat's design in two kernels, each with a hand-written backward:

1. *project*: the EWA projection of every Gaussian into every camera, the same computation as
   :func:`~physmani_ms.world_model.rasterizer.splat` (2D means [C, N, 2] px, conics [C, N, 3],
   camera depths [C, N] m, 3-sigma pixel boxes [C, N, 4], per-camera depth order); its backward
   carries the gradients of means2d, conics and depths to the means, quaternions (wxyz) and
   scales;
2. *composite*: bin into 16x16 tiles, depth-sorted per tile; composite each tile front to back,
   saving each pixel's final transmittance and last contributing Gaussian; run the backward back
   to front from those, for the 2D means, conics, depths, opacities and colours.

Work is spread over ``torch.get_num_threads()`` threads, by blocks of Gaussians and by
(camera, tile); per-Gaussian gradients are summed in a fixed order, so results do not depend on
the thread count. The threads are torch's own OpenMP pool: with a pool of its own, the kernel
waited on the cores that torch's idle OpenMP threads spin on after each op, and an update of the
world model took 1.2-1.4x longer (``docs/world_model/experiments.md``, round 15). Conventions and
shapes are ``rasterizer.rasterize``'s; float32 and float64.

The build needs a C++ compiler with OpenMP (g++'s ``-fopenmp``) and ninja (the ``ninja`` package
from PyPI, installed with physmani-ms) and no GPU toolkit. ``make setup`` builds it, as does
``physmani-ms build-native``; otherwise the first call does (about 40 s on 2 cores). The library
lands in torch's extension cache (``$TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``) and is rebuilt when the source changes.
"""

from __future__ import annotations

import functools
import os
import shutil
import sysconfig
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("csrc") / "native_rasterizer.cpp"
EXTENSION_NAME = "physmani_native_rasterizer"


class NativeBuildError(RuntimeError):
    """The native rasteriser cannot be built on this machine."""


def build(verbose: bool = False):
    """Build the C++ extension (once per source version) and import it."""
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        raise NativeBuildError(f"the native CPU rasteriser needs a C++ compiler and {compiler!r} is not on PATH "
                               "(Debian: apt install g++); or pass backend='torch'")
    scripts = sysconfig.get_path("scripts")  # pip's ninja sits beside this interpreter, maybe not on PATH
    path = os.environ.get("PATH", "")
    if scripts not in path.split(os.pathsep):
        os.environ["PATH"] = scripts + os.pathsep + path
    from torch.utils.cpp_extension import load

    try:
        return load(EXTENSION_NAME, [str(SOURCE)], extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp"],
                    verbose=verbose)
    except (RuntimeError, OSError) as err:  # a compiler or linker error; its output is in the chained error
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise NativeBuildError(f"building the native CPU rasteriser failed ({first}); run `physmani-ms "
                               "build-native --verbose` for the compiler's output, or pass backend='torch'") from err


extension = functools.cache(build)


class NativeRasterize(torch.autograd.Function):
    """Differentiable in means, quats, scales, opacities and colours; see the module docstring."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, viewmats, Ks, width, height, with_depth, planes,
                constants):
        ext = extension()
        dtype = means.dtype
        inputs = [t.to(dtype).contiguous() for t in (means, quats, scales, opacities, colors, viewmats, Ks)]
        means, quats, scales, opacities, colors, viewmats, Ks = inputs
        near_plane, far_plane, eps2d = planes
        means2d, conics, depths, boxes, order = ext.project(means, quats, scales, viewmats, Ks, width, height,
                                                            near_plane, far_plane, eps2d)
        out, alpha, t_final, last, offsets, entries = ext.forward(means2d, conics, depths, opacities, colors, boxes,
                                                                  order, width, height, with_depth, *constants)
        ctx.save_for_backward(*inputs, means2d, conics, depths, boxes, offsets, entries, out, alpha, t_final, last)
        ctx.size, ctx.eps2d, ctx.constants = (width, height), eps2d, constants
        return out, alpha

    @staticmethod
    def backward(ctx, v_out, v_alpha):
        (means, quats, scales, opacities, colors, viewmats, Ks, means2d, conics, depths, boxes, offsets, entries, out,
         alpha, t_final, last) = ctx.saved_tensors
        v_out = torch.zeros_like(out) if v_out is None else v_out.contiguous()
        v_alpha = torch.zeros_like(alpha) if v_alpha is None else v_alpha.contiguous()
        ext = extension()
        v_means2d, v_conics, v_depths, v_opacities, v_colors = ext.backward(
            means2d, conics, depths, opacities, colors, boxes, offsets, entries, out, alpha, t_final, last, v_out,
            v_alpha, *ctx.size, *ctx.constants)
        v_means, v_quats, v_scales = ext.project_backward(means, quats, scales, viewmats, Ks, *ctx.size, ctx.eps2d,
                                                          v_means2d, v_conics, v_depths)
        return v_means, v_quats, v_scales, v_opacities, v_colors, None, None, None, None, None, None, None


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int, with_depth: bool,
              near_plane: float, far_plane: float, eps2d: float, alpha_min: float, alpha_max: float, t_min: float):
    """Rendered colours [C, H, W, 3 (+1 expected depth)] and alphas [C, H, W, 1] of N Gaussians
    (inputs as ``rasterizer.rasterize``'s)."""
    return NativeRasterize.apply(means, quats, scales, opacities, colors, viewmats, Ks, width, height, with_depth,
                                 (near_plane, far_plane, eps2d), (alpha_min, alpha_max, t_min))


def project(means, quats, scales, viewmats, Ks, width: int, height: int, near_plane: float, far_plane: float,
            eps2d: float):
    """The native projection alone, no gradient: (means2d, conics, depths, boxes, order), the
    fields of ``rasterizer.Splats`` in the same conventions."""
    dtype = means.dtype
    args = [t.detach().to(dtype).contiguous() for t in (means, quats, scales, viewmats, Ks)]
    return extension().project(*args, width, height, near_plane, far_plane, eps2d)
