"""What ``wm-eval`` shows people: the Table-2 Markdown, and three figures.

- ``forecast_table(combined)``: Table 2 across the run's tasks, one row per task, method and
  horizon (+1/+5/+10 steps = 50/250/500 ms), then the tracking table (each method's state after
  every update against the truth, and the static-slot collapses it recovered from);
- ``psnr_over_time.png``: for episode 0, each method's PSNR at every frame, averaged over the
  forecasts 1 ... horizon made there (as the paper's PSNR-per-timestep figure);
- ``future_frames.png``: the front camera's ground truth beside each method's forecast at
  +1/+5/+10, with the moving target outlined in red from the ground truth's segmentation;
- ``velocity.png``: PhysMani's six basic velocity components V_t at one frame, painted on the
  Gaussians and rendered from the front camera (blue negative, red positive, each component
  scaled to its own largest magnitude, given in its title), as the paper's Fig. 6.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from physmani_ms.figures import pyplot, save_png

COLUMNS = (("psnr", "PSNR ↑", "{:.2f}"), ("logrmse", "logRMSE ↓", "{:.3f}"), ("ssim", "SSIM ↑", "{:.3f}"),
           ("lpips", "LPIPS ↓", "{:.3f}"), ("target_psnr", "target PSNR ↑", "{:.2f}"),
           ("traj_err", "Traj. err. (m) ↓", "{:.4f}"), ("track_err", "Track. err. (m) ↓", "{:.4f}"))
COMPONENT_NAMES = ("v_x", "v_y", "v_z", "w_z", "w_y", "w_x")


def _fmt(value, pattern: str) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else pattern.format(value)


def forecast_table(combined: dict) -> str:
    tasks = combined["tasks"]
    first = next(iter(tasks.values()))
    lines = [f"# World-model forecasts (preset `{first['preset']}`, {first['stream']} streams)", "",
             f"{first['frames_per_episode']} frames per episode at {first['dt'] * 1000:.0f} ms; LPIPS {first['lpips']}.",
             f"Settings over the preset: {first['overrides'] or 'none'}.", "",
             "| task | seeds | method | horizon | " + " | ".join(c[1] for c in COLUMNS) + " | ms / update |",
             "|---|---|---|---|" + "---|" * (len(COLUMNS) + 1)]
    for env_id, summary in tasks.items():
        for name, entry in summary["methods"].items():
            for key in sorted((k for k in entry if k.startswith("h") and k != "h0"), key=lambda k: int(k[1:])):
                cells = [_fmt(entry[key].get(metric), pattern) for metric, _, pattern in COLUMNS]
                ms = _fmt(entry.get("ms_per_update"), "{:.0f}")
                lines.append(f"| {env_id} | {summary['seeds']} | {name} | +{key[1:]} ({int(key[1:]) * summary['dt'] * 1000:.0f} ms) | "
                             + " | ".join(cells) + f" | {ms} |")
    lines += ["", "Tracking: each method's current target estimate after every update, against the simulator's truth.", "",
              "| task | method | traj. err. mean (m) | traj. err. max (m) | track. err. mean (m) | collapses recovered | relocations |",
              "|---|---|---|---|---|---|---|"]
    for env_id, summary in tasks.items():
        for name, entry in summary["methods"].items():
            if "h0" in entry:
                now = entry["h0"]
                lines.append(f"| {env_id} | {name} | {_fmt(now.get('traj_err'), '{:.4f}')} | {_fmt(now.get('traj_err_max'), '{:.4f}')} | "
                             f"{_fmt(now.get('track_err'), '{:.4f}')} | {entry.get('collapses', '–')} | {entry.get('relocations', '–')} |")
    return "\n".join(lines) + "\n"


def _figure(rows: int, cols: int, size: float = 2.2):
    fig, axes = pyplot().subplots(rows, cols, figsize=(size * cols, size * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    return fig, axes


def psnr_over_time_png(path: Path, summary: dict) -> None:
    fig, ax = pyplot().subplots(figsize=(6, 3.2))
    dt = summary["dt"]
    for name, series in summary["psnr_over_time"].items():
        ax.plot([(k + 1) * dt for k in range(len(series))], series, marker=".", label=name)
    ax.set_xlabel("time of the update (s)")
    ax.set_ylabel(f"PSNR (dB), mean of +1..+{summary['horizon']}")
    ax.set_title(f"{summary['env_id']}, seed {summary['seeds'][0]}")
    ax.grid(alpha=0.3)
    ax.legend()
    save_png(fig, path)


def outlined(rgb: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """[H, W, 3] image with the boundary pixels of ``mask`` [H, W] painted red."""
    m = mask.bool()
    inner = m.clone()
    inner[1:-1, 1:-1] = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    img = rgb.clamp(0, 1).numpy().copy()
    img[(m & ~inner).numpy()] = (1.0, 0.0, 0.0)
    return img


def future_frames_png(path: Path, views: dict, outlines: list, horizons: list, env_id: str, t: float,
                      dt: float) -> None:
    fig, axes = _figure(len(views), len(horizons))
    for r, (name, images) in enumerate(views.items()):
        for c, (img, mask) in enumerate(zip(images, outlines)):
            axes[r, c].imshow(outlined(img, mask), interpolation="nearest")
            if r == 0:
                axes[r, c].set_title(f"+{horizons[c]} ({horizons[c] * dt * 1000:.0f} ms)")
        axes[r, 0].set_ylabel(name)
    fig.suptitle(f"{env_id}: front camera, forecasts made at t = {t:.2f} s")
    save_png(fig, path)


def velocity_png(path: Path, model, env_id: str, t: float) -> None:
    import matplotlib

    cmap = matplotlib.colormaps["coolwarm"]
    _, components = model.velocity_components()
    fig, axes = _figure(2, 3)
    for i, name in enumerate(COMPONENT_NAMES):
        value = components[:, i]
        scale = float(value.abs().max().clamp_min(1e-9))
        colors = torch.as_tensor(cmap((0.5 + 0.5 * value / scale).cpu().numpy())[:, :3], dtype=torch.float32)
        view = model.render(colors=colors.to(components.device), viewmats=model.viewmats[:1], Ks=model.Ks[:1])
        ax = axes[i // 3, i % 3]
        ax.imshow(view.rgb[0].clamp(0, 1).cpu().numpy(), interpolation="nearest")
        unit = "m/s" if i < 3 else "rad/s"
        ax.set_title(f"{name} (±{scale:.3g} {unit})")
    fig.suptitle(f"{env_id}: basic velocity components at t = {t:.2f} s")
    save_png(fig, path)
