"""The native CPU compositor behind ``rasterize(..., backend="native")``: a C++ extension built
once with torch's own extension builder, wrapped in a ``torch.autograd.Function``.

It takes Gaussians already projected by :func:`~physmani_ms.world_model.rasterizer.splat`
(2D means [C, N, 2] px, conics [C, N, 3], camera depths [C, N] m, pixel boxes [C, N, 4] and the
per-camera depth order) with opacities [N] and colours [N, 3], and composites them as gsplat's
``rasterize_to_pixels`` does: bin into 16x16 tiles, depth-sorted per tile; composite each tile
front to back, saving each pixel's final transmittance and last contributing Gaussian; run the
backward back to front from those, with hand-written gradients for the means, conics, depths,
opacities and colours. The projection before it stays in torch (autograd carries those gradients
on to the means, quaternions and scales). Work is spread over ``torch.get_num_threads()``
threads by (camera, tile); per-Gaussian gradients are summed in a fixed order, so results do
not depend on the thread count.

The build needs a C++ compiler and ninja (the ``ninja`` package from PyPI, installed with
physmani-ms) and no GPU toolkit. ``make setup`` builds it, as does ``physmani-ms build-native``;
otherwise the first call does (about 40 s on 2 cores).
The library lands in torch's extension cache (``$TORCH_EXTENSIONS_DIR``, by default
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
        return load(EXTENSION_NAME, [str(SOURCE)], extra_cflags=["-O3"], verbose=verbose)
    except (RuntimeError, OSError) as err:  # a compiler or linker error: its output went to stderr
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise NativeBuildError(f"building the native CPU rasteriser failed ({first}); run `physmani-ms "
                               "build-native --verbose` for the compiler's output, or pass backend='torch'") from err


extension = functools.cache(build)


class NativeComposite(torch.autograd.Function):
    """Differentiable in means2d, conics, depths, opacities and colours; see the module docstring."""

    @staticmethod
    def forward(ctx, means2d, conics, depths, opacities, colors, boxes, order, width, height, with_depth,
                constants):
        ext = extension()
        floats = [t.contiguous() for t in (means2d, conics, depths, opacities, colors)]
        out, alpha, t_final, last, offsets, entries = ext.forward(*floats, boxes, order, width, height,
                                                                  with_depth, *constants)
        ctx.save_for_backward(*floats, boxes, offsets, entries, out, alpha, t_final, last)
        ctx.size, ctx.constants = (width, height), constants
        return out, alpha

    @staticmethod
    def backward(ctx, v_out, v_alpha):
        *floats, boxes, offsets, entries, out, alpha, t_final, last = ctx.saved_tensors
        v_out = torch.zeros_like(out) if v_out is None else v_out.contiguous()
        v_alpha = torch.zeros_like(alpha) if v_alpha is None else v_alpha.contiguous()
        grads = extension().backward(*floats, boxes, offsets, entries, out, alpha, t_final, last, v_out, v_alpha,
                                     *ctx.size, *ctx.constants)
        return (*grads, None, None, None, None, None, None)


def composite(means2d, conics, depths, opacities, colors, boxes, order, width: int, height: int,
              with_depth: bool, alpha_min: float, alpha_max: float, t_min: float):
    """Rendered colours [C, H, W, 3 (+1 expected depth)] and alphas [C, H, W, 1]."""
    return NativeComposite.apply(means2d, conics, depths, opacities, colors, boxes.to(torch.int32).contiguous(),
                                 order.contiguous(), width, height, with_depth, (alpha_min, alpha_max, t_min))

