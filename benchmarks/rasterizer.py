"""Forward+backward time of the Gaussian rasteriser: the pure-torch path on CPU, and on CUDA
(where present) gsplat beside the same torch path on the same GPU, in one process.

    .venv/bin/python benchmarks/rasterizer.py [--gaussians 5000] [--size 64 128] [--cameras 4]

Writes rasterizer.{json,md} under --out. Scenes are random Gaussians (scales 1-4 cm) in front of
the cameras, as in a table-top view; cost grows with splat size.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.world_model.rasterizer import rasterize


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


def time_fn(fn, params, viewmats, Ks, size, repeats: int, device: str) -> float:
    def once():
        colors, alphas = fn(*params, viewmats, Ks, size, size, render_mode="RGB+ED")
        (colors.sum() + alphas.sum()).backward()

    once()  # warm-up
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        once()
    if device == "cuda":
        torch.cuda.synchronize()
    return 1000 * (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gaussians", type=int, default=5000)
    parser.add_argument("--size", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()
    rows, results = [], {}
    for size in args.size:
        params, viewmats, Ks = scene(args.gaussians, args.cameras, size, "cpu")
        cpu = time_fn(rasterize_torch, params, viewmats, Ks, size, args.repeats, "cpu")
        results[f"cpu_torch_{size}"] = cpu
        rows.append(f"| CPU | torch | {size} | {cpu:.0f} | 1.00 |")
        if torch.cuda.is_available():
            params, viewmats, Ks = scene(args.gaussians, args.cameras, size, "cuda")
            torch_gpu = time_fn(rasterize_torch, params, viewmats, Ks, size, args.repeats, "cuda")
            gsplat = time_fn(rasterize, params, viewmats, Ks, size, args.repeats, "cuda")
            results.update({f"cuda_torch_{size}": torch_gpu, f"cuda_gsplat_{size}": gsplat})
            rows.append(f"| {torch.cuda.get_device_name()} | torch | {size} | {torch_gpu:.1f} | 1.00 |")
            rows.append(f"| {torch.cuda.get_device_name()} | gsplat | {size} | {gsplat:.1f} | {gsplat / torch_gpu:.2f} |")
    table = "\n".join([
        f"{args.gaussians} Gaussians, {args.cameras} cameras, forward+backward, mean of {args.repeats}.", "",
        "| device | path | px | ms | x torch on that device |", "|---|---|---:|---:|---:|", *rows]) + "\n"
    print(table)
    write_text_atomic(args.out / "rasterizer.json", json.dumps(results, indent=2))
    write_text_atomic(args.out / "rasterizer.md", table)


if __name__ == "__main__":
    main()
