"""Where the time of one world-model update goes, on a recorded stream of a real task.

    .venv/bin/python benchmarks/world_model_profile.py [--env-id ID] [--preset small] [--rasterizer native]

After the canonical fit and a few warm-up updates, one velocity-stage iteration (the bulk of an
update: T of its T + T' iterations) is taken apart, each part timed alone on the model's current
state with random output gradients, forward + backward:

- field + integrator: f_vel and the RK2 step from t' to t;
- rasteriser: projection and compositing of the update's views;
- losses: L1 + SSIM on RGB and depth (Eq. 4);
- optimiser: the Adam steps of f_vel and the pose.

It also times whole iterations (what the parts leave of one is Python and autograd overhead)
and whole updates. Writes world_model_profile.{json,md} under --out.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from physmani_ms.world_model.losses import render_loss
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.rasterizer import render
from physmani_ms.world_model_eval.streams import record_stream

from bench_report import write_report


def mean_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1000 * (time.perf_counter() - start) / repeats


def backward_from(outputs, generator):
    """Backward of ``outputs`` with random output gradients (fixed seed)."""
    outputs = [o for o in outputs if o is not None and o.requires_grad]
    grads = [torch.randn(o.shape, generator=generator, dtype=o.dtype) for o in outputs]
    torch.autograd.backward(outputs, grads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="PhysManiDepositRubbish-v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--rasterizer", default=None, help="rasterize() backend (default: by device)")
    parser.add_argument("--warm-updates", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    stream = record_stream(args.env_id, args.seed, args.warm_updates + 3)
    model = WorldModel(world_model_config(args.preset, {"rasterizer": args.rasterizer}))
    model.fit_canonical(stream.frames[0])
    k = args.warm_updates + 1
    for j in range(1, k):
        model.update(stream.frames[j], j * stream.dt)
    frame, t = model.prepare(stream.frames[k]), k * stream.dt
    g, cfg = model.gaussians, model.config
    views = model._views(torch.arange(len(frame.viewmats)), 0)
    width, height = frame.size
    gen = torch.Generator().manual_seed(0)
    velocity_optimizers = [model._velocity_optimizer, model._pose_optimizer]

    def field_and_integrator():
        backward_from(model._integrate(g.means, g.quats, model.time, t), gen)

    with torch.no_grad():
        means, quats = model._integrate(g.means, g.quats, model.time, t)
    means, quats = means.requires_grad_(True), quats.requires_grad_(True)

    def rasteriser():
        out = render(g, frame.viewmats[views], frame.Ks[views], width, height, means=means, quats=quats,
                     backend=cfg.rasterizer)
        backward_from([out.rgb, out.depth, out.alpha], gen)

    with torch.no_grad():
        view = render(g, frame.viewmats[views], frame.Ks[views], width, height, means=means, quats=quats,
                      backend=cfg.rasterizer)
    rgb, depth = view.rgb.clone().requires_grad_(True), view.depth.clone().requires_grad_(True)

    def losses():
        render_loss(rgb, depth, frame.rgb[views], frame.depth[views], cfg.lambda_ssim, cfg.depth_scale).backward()

    def optimiser():
        for opt in velocity_optimizers:
            opt.step()

    def iteration():
        loss = model._loss(frame, views, *model._integrate(g.means, g.quats, model.time, t))
        model._step(loss, velocity_optimizers, [])

    parts = {"field + integrator": mean_ms(field_and_integrator, args.repeats),
             "rasteriser": mean_ms(rasteriser, args.repeats),
             "losses (L1 + SSIM)": mean_ms(losses, args.repeats)}
    field_and_integrator()  # gradients for the optimiser steps
    parts["optimiser (Adam)"] = mean_ms(optimiser, args.repeats)
    iteration_ms = mean_ms(iteration, args.repeats)
    parts["Python and autograd overhead"] = iteration_ms - sum(parts.values())
    update_ms = []
    for j in range(k, len(stream.frames)):
        update_ms.append(model.update(stream.frames[j], j * stream.dt).ms)
    update = sum(update_ms) / len(update_ms)
    iterations = cfg.update.velocity_iters + cfg.update.refine_iters
    device = "cuda" if g.means.is_cuda else f"cpu ({torch.get_num_threads()} threads)"
    rows = [f"| {name} | {ms:.1f} | {100 * ms / iteration_ms:.0f}% |" for name, ms in parts.items()]
    text = "\n".join([
        f"{args.env_id} seed {args.seed}, preset {args.preset}, rasteriser {cfg.rasterizer or 'default'}, {device}, "
        f"{g.means.shape[0]} Gaussians, {len(views)} views at {width}x{height}; one velocity-stage iteration, "
        f"forward + backward, mean of {args.repeats}.", "",
        "| part | ms | share of an iteration |", "|---|---:|---:|", *rows,
        f"| **iteration** | **{iteration_ms:.1f}** | 100% |", "",
        f"- one update (T = {cfg.update.velocity_iters} iterations as above, then T' = {cfg.update.refine_iters} without the "
        f"field), mean of {len(update_ms)}: {update:.0f} ms",
    ])
    out = {"env_id": args.env_id, "seed": args.seed, "preset": args.preset, "rasterizer": cfg.rasterizer,
           "device": device, "parts_ms": parts, "iteration_ms": iteration_ms,
           "update_ms": update, "iterations_per_update": iterations}
    write_report(args.out, "world_model_profile", out, text)


if __name__ == "__main__":
    main()
