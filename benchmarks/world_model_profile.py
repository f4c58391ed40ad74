"""Where the time of one world-model update goes, on a recorded stream of a real task (cached
under ``<out>/streams``, as ``world_model_speedups.py`` keeps them).

    .venv/bin/python benchmarks/world_model_profile.py [--env-id ID] [--preset small] [--rasterizer native] \
        [--set KEY=VALUE ...]

After the canonical fit and a few warm-up updates, one update is taken apart, each part timed
alone on the model's current state (forward + backward, with random output gradients where a
part has no loss of its own), and counted as often as an update runs it:

- per velocity-stage iteration (T of them): f_vel and the RK2 step from t' to t of the Gaussians
  not held still; the rasteriser
  (projection and compositing of the iteration's views); the L1 + SSIM losses on RGB and depth
  (Eq. 4); the point, rigidity and history terms; the Adam steps of f_vel and the pose;
- per refinement iteration (T'): the rasteriser, the losses and the Adam step of every property;
- once: the still bodies' verdicts (``StillBodies.judge``), the back-projection of the frame's
  points (``seen_points``, at the frame's resolution, with the points offsets, without the still
  ids' points), the rollback snapshot, and the recovery after the update (the ICP of every id
  not held onto its points, and f_vel's refit to the history where it moves one).

The parts' sum against the whole update's time leaves Python and autograd overhead. Writes
world_model_profile.{json,md} under --out.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch

from physmani_ms.config_overrides import parse_overrides
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.losses import point_loss, render_loss, rigidity_loss
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.rasterizer import render
from physmani_ms.world_model_eval.streams import cached_stream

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
    parser.add_argument("--set", nargs="*", default=[], help="KEY=VALUE world-model settings over the preset, by dotted path")
    parser.add_argument("--warm-updates", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--updates", type=int, default=5, help="whole updates timed after the parts")
    parser.add_argument("--frames", type=int, default=60, help="of the cached stream, whose first frames are taken")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()

    stream = cached_stream(args.out / "streams", args.env_id, args.seed, args.frames)
    stream.frames = stream.frames[:args.warm_updates + 2 + args.updates]
    model = WorldModel(world_model_config(args.preset, {"rasterizer": args.rasterizer,
                                                        **parse_overrides(args.set, "recovery.icp_points=512")}))
    model.fit_canonical(stream.frames[0])
    k = args.warm_updates + 1
    for j in range(1, k):
        model.update(stream.frames[j], j * stream.dt)
    whole = copy.deepcopy(model)  # the whole updates are timed on it: the parts' optimiser steps change the model
    frame, t = model.prepare(stream.frames[k]), k * stream.dt
    g, cfg = model.gaussians, model.config
    views = model._views(torch.arange(len(frame.viewmats)), 0)
    width, height = frame.size
    gen = torch.Generator().manual_seed(0)
    velocity_optimizers = [model._velocity_optimizer, model._pose_optimizer]

    moving = (~model.held).nonzero()[:, 0]  # f_vel carries the Gaussians not held still

    def field_and_integrator():
        backward_from(model._integrate(g.means[moving], g.quats[moving], model.time, t, model.codes(moving)), gen)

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

    raw = stream.frames[k]
    still = model.still_bodies.judge(raw)[0] if model.still_bodies is not None else set()
    seen = model.seen_points(raw, leave_out=still)
    observed = model._observed_points(seen)

    def point_term():
        point_loss(means, g.labels, *observed).backward()

    def rigidity_term():
        rigidity_loss(means, model.neighbours, model.rest_distances).backward()

    codes = model.codes().detach().requires_grad_(True)  # f_code runs once per iteration, in the field's part

    def history_term():
        model._history_loss(codes).backward()

    def refine_optimiser():
        model._refine_optimizer.step()

    def snapshot():
        copy.deepcopy([obj.state_dict() for obj in model._stateful()])

    def seen_points():
        model.seen_points(raw, leave_out=still)

    def still_bodies():
        model.still_bodies.judge(raw)

    def recovery():
        copy.deepcopy(model).recover_lost(seen)

    def copy_only():
        copy.deepcopy(model)

    T, T_refine = cfg.update.velocity_iters, cfg.update.refine_iters
    per_update = {  # name: (ms of one, times per update)
        "field + integrator": (mean_ms(field_and_integrator, args.repeats), T),
        "rasteriser": (mean_ms(rasteriser, args.repeats), T + T_refine),
        "losses (L1 + SSIM)": (mean_ms(losses, args.repeats), T + T_refine),
        "point term": (mean_ms(point_term, args.repeats) if cfg.update.lambda_points > 0 else 0.0, T),
        "rigidity term": (mean_ms(rigidity_term, args.repeats) if model.neighbours is not None else 0.0, T),
        "history term": (mean_ms(history_term, args.repeats) if len(model.history) > 1 else 0.0, T),
    }
    field_and_integrator()  # gradients for the optimiser steps
    per_update["Adam (f_vel and the pose)"] = (mean_ms(optimiser, args.repeats), T)
    model.gaussians.means.grad = torch.zeros_like(model.gaussians.means)
    per_update["Adam (every property)"] = (mean_ms(refine_optimiser, args.repeats), T_refine)
    per_update["still bodies (judge)"] = (mean_ms(still_bodies, args.repeats) if model.still_bodies is not None else 0.0, 1)
    per_update["back-projection (seen_points)"] = (mean_ms(seen_points, args.repeats), 1)
    per_update["rollback snapshot"] = (mean_ms(snapshot, args.repeats), 1)
    per_update["recovery (ICP, refit)"] = (max(0.0, mean_ms(recovery, args.repeats) - mean_ms(copy_only, args.repeats)), 1)
    update_ms = []
    for j in range(k, len(stream.frames)):
        update_ms.append(whole.update(stream.frames[j], j * stream.dt).ms)
    update = sum(update_ms) / len(update_ms)
    parts = {name: ms * times for name, (ms, times) in per_update.items()}
    parts["Python and autograd overhead"] = update - sum(parts.values())
    device = "cuda" if g.means.is_cuda else f"cpu ({torch.get_num_threads()} threads)"
    rows = [f"| {name} | {per_update[name][0]:.1f} | {per_update[name][1]} | {100 * ms / update:.0f}% |"
            if name in per_update else f"| {name} | | | {100 * ms / update:.0f}% |" for name, ms in parts.items()]
    text = "\n".join([
        f"{args.env_id} seed {args.seed}, preset {args.preset} {' '.join(args.set) or '(as it is)'}, rasteriser {cfg.rasterizer or 'default'}, {device}, "
        f"{g.means.shape[0]} Gaussians, {len(views)} views at {width}x{height}, T = {T}, T' = {T_refine}; each part "
        f"timed alone, forward + backward, mean of {args.repeats}; the update's mean over {len(update_ms)} updates.", "",
        "| part | ms each | per update | share of an update |", "|---|---:|---:|---:|", *rows,
        f"| **update** | **{update:.0f}** | | 100% |",
    ])
    out = {"env_id": args.env_id, "seed": args.seed, "preset": args.preset, "rasterizer": cfg.rasterizer,
           "device": device, "parts_ms_each": {name: ms for name, (ms, _) in per_update.items()},
           "parts_per_update": {name: times for name, (_, times) in per_update.items()},
           "shares": {name: ms / update for name, ms in parts.items()}, "update_ms": update}
    write_report(args.out, "world_model_profile", out, text)


if __name__ == "__main__":
    main()
