"""Forward+backward time of the Gaussian rasteriser: the native CPU kernel against the pure-torch
path on the same scenes in one process, and on CUDA (where present) gsplat against both, with
gsplat's outputs and gradients compared to the native kernel's.

    .venv/bin/python benchmarks/rasterizer.py [--gaussians 5000 30000] [--size 64 128] [--cameras 4]

Writes rasterizer.{json,md} under --out. Scenes are random Gaussians (scales 1-4 cm) in front of
the cameras, as in a table-top view; cost grows with splat size. Times are means over
--repeats calls after one warm-up (--torch-repeats for the slow torch path).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from tqdm import tqdm

from physmani_ms.world_model.rasterizer import rasterize

from bench_report import write_report


def scene(n: int, cameras: int, size: int, device: str):
    g = torch.Generator().manual_seed(0)
    means = torch.cat([torch.rand(n, 2, generator=g) * 0.6 - 0.3, 0.8 + 0.4 * torch.rand(n, 1, generator=g)], 1)
    params = [means, torch.randn(n, 4, generator=g), 0.01 + 0.03 * torch.rand(n, 3, generator=g),
              0.2 + 0.7 * torch.rand(n, generator=g), torch.rand(n, 3, generator=g)]
    viewmats = torch.eye(4).expand(cameras, 4, 4).clone()
    viewmats[:, 0, 3] = torch.linspace(-0.05, 0.05, cameras)
    f = 0.9 * size
    Ks = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]).expand(cameras, 3, 3).clone()
    return [p.to(device).requires_grad_(True) for p in params], viewmats.to(device), Ks.to(device)


def render_and_grads(params, viewmats, Ks, size: int, backend: str):
    """Outputs [C, H, W, 5] (RGB, expected depth, alpha) and the gradients of their sum."""
    colors, alphas = rasterize(*params, viewmats, Ks, size, size, render_mode="RGB+ED", backend=backend)
    out = torch.cat([colors, alphas], -1)
    return out.detach(), torch.autograd.grad(out.sum(), params)


def time_ms(params, viewmats, Ks, size: int, backend: str, repeats: int) -> float:
    sync = torch.cuda.synchronize if params[0].is_cuda else (lambda: None)
    render_and_grads(params, viewmats, Ks, size, backend)  # warm-up
    sync()
    start = time.perf_counter()
    for _ in range(repeats):
        render_and_grads(params, viewmats, Ks, size, backend)
    sync()
    return 1000 * (time.perf_counter() - start) / repeats


def max_rel_grad_diff(grads, ref_grads) -> float:
    """Largest gradient difference over any parameter, relative to that parameter's largest entry."""
    return max(float((g.cpu() - r.cpu()).abs().max() / r.abs().max().clamp_min(1e-30)) for g, r in zip(grads, ref_grads))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gaussians", type=int, nargs="+", default=[5000, 30000])
    parser.add_argument("--size", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--torch-repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()
    cpu = f"CPU, {torch.get_num_threads()} threads"
    rows, gpu_rows, results = [], [], []
    cases = [(n, size) for n in args.gaussians for size in args.size]
    for n, size in tqdm(cases, desc="scenes"):
        params, viewmats, Ks = scene(n, args.cameras, size, "cpu")
        native = time_ms(params, viewmats, Ks, size, "native", args.repeats)
        torch_ms = time_ms(params, viewmats, Ks, size, "torch", args.torch_repeats)
        result = {"gaussians": n, "size": size, "cameras": args.cameras, "device": cpu,
                  "native_ms": native, "torch_ms": torch_ms, "torch_over_native": torch_ms / native}
        rows.append(f"| {n} | {size} | {torch_ms:.0f} | {native:.1f} | {torch_ms / native:.1f} |")
        if torch.cuda.is_available():
            ref_out, ref_grads = render_and_grads(params, viewmats, Ks, size, "native")
            gparams, gviewmats, gKs = scene(n, args.cameras, size, "cuda")
            out, grads = render_and_grads(gparams, gviewmats, gKs, size, "gsplat")
            gsplat = time_ms(gparams, gviewmats, gKs, size, "gsplat", args.repeats)
            torch_gpu = time_ms(gparams, gviewmats, gKs, size, "torch", args.repeats)
            result.update({"gpu": torch.cuda.get_device_name(), "gsplat_ms": gsplat, "torch_cuda_ms": torch_gpu,
                           "gsplat_vs_native_max_abs_out": float((out.cpu() - ref_out).abs().max()),
                           "gsplat_vs_native_max_rel_grad": max_rel_grad_diff(grads, ref_grads)})
            gpu_rows.append(f"| {n} | {size} | {torch_gpu:.1f} | {gsplat:.2f} | {native:.1f} | "
                            f"{result['gsplat_vs_native_max_abs_out']:.2e} | {result['gsplat_vs_native_max_rel_grad']:.2e} |")
        results.append(result)
    lines = [f"{args.cameras} cameras, forward+backward, {cpu}; native: mean of {args.repeats}, "
             f"torch: mean of {args.torch_repeats}, after one warm-up each.", "",
             "| Gaussians | px | torch ms | native ms | torch / native |", "|---:|---:|---:|---:|---:|", *rows]
    if gpu_rows:
        lines += ["", f"On {torch.cuda.get_device_name()}, against the native kernel on the CPU above:", "",
                  "| Gaussians | px | torch (CUDA) ms | gsplat ms | native (CPU) ms | max abs out diff | max rel grad diff |",
                  "|---:|---:|---:|---:|---:|---:|---:|", *gpu_rows]
    write_report(args.out, "rasterizer", results, "\n".join(lines))


if __name__ == "__main__":
    main()
