"""``physmani-ms wm-eval``: online future-frame forecasting on PhysMani streams (paper Table 2).

For every episode (seeds S, S+1, ...) a stream of ``frames`` four-camera RGB-D frames is
recorded (:mod:`streams`). Each model fits its canonical Gaussians on frame 0; then, at every
frame k >= 1, it is updated with frame k and forecasts k+1 ... k+horizon, and every forecast is
compared with the frame observed then, at the model's resolution. Methods, on the same frames:

- ``ours``: :class:`WorldModel` (PhysMani);
- ``static``: ours' current reconstruction held still (no extra fitting, so no time of its own);
- ``const_vel``: the target's observed centre extrapolated at its finite-difference velocity
  between frames k-1 and k (a centre only, so trajectory error only);
- ``freegave_online``: :class:`FreeGaveOnline`, refit on a window of frames in the same budget.

The target's true centre at frame k is the mean of its back-projected pixels (segmentation of
all cameras); a model's predicted centre is the mean of its target Gaussians, those initialised
from target pixels. Metrics are in :mod:`metrics`; LPIPS (:mod:`lpips`) only with a local
weights file (``lpips_weights``), and the output says it was skipped otherwise.

Each episode's raw figures are written to ``<out>/episodes/<env_id>_seed<S>.json`` when it ends
and reused by a rerun with the same settings, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.tasks import check_env_ids
from physmani_ms.world_model import metrics
from physmani_ms.world_model.freegave import FreeGaveOnline
from physmani_ms.world_model.lpips import LPIPS
from physmani_ms.world_model.online import WorldModel, preset, resample
from physmani_ms.world_model.streams import Stream, record_stream

METHODS = ("ours", "static", "const_vel", "freegave_online")
REPORT_HORIZONS = (1, 5, 10)
IMAGE_METRICS = ("psnr", "ssim", "logrmse", "target_psnr")
LPIPS_NOTE = "skipped: no --lpips-weights file given (its backbone weights cannot be fetched offline, NOTES.md Sec. 3)"


@dataclass
class EvalSettings:
    env_id: str
    episodes: int = 3
    seed: int = 0
    horizon: int = 10
    preset: str = "small"
    frames: int = 24  # per episode: frame 0 for the canonical fit, then one update per frame
    methods: tuple[str, ...] = METHODS
    compile: bool = False
    lpips_weights: str | None = None  # an lpips.LPIPS(net="alex") state dict, see world_model/lpips.py

    def validate(self) -> None:
        check_env_ids([self.env_id])
        preset(self.preset)
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method {bad[0]!r}; allowed: {', '.join(METHODS)}")
        if self.episodes < 1 or self.horizon < 1:
            raise ValueError(f"episodes ({self.episodes}) and horizon ({self.horizon}) must be >= 1")
        if self.frames < self.horizon + 2:
            raise ValueError(f"frames={self.frames} must be at least horizon + 2 = {self.horizon + 2}")


@dataclass
class EpisodeResult:
    """Raw figures of one episode (frames ``dt`` s apart): ``samples[method][h][metric]``
    lists over frames k, ``ms[method]`` per update, ``psnr_over_time[method]`` the mean PSNR
    over horizons per k."""

    seed: int
    dt: float
    samples: dict = field(default_factory=dict)
    ms: dict = field(default_factory=dict)
    psnr_over_time: dict = field(default_factory=dict)

    def add(self, method: str, h: int, values: dict) -> None:
        per_h = self.samples.setdefault(method, {}).setdefault(str(h), {})
        for name, value in values.items():
            per_h.setdefault(name, []).append(value)


def fitted_models(methods) -> list[tuple[str, type[WorldModel]]]:
    """The models a run fits: ``static`` needs ours' reconstruction."""
    return [(name, cls) for name, cls in (("ours", WorldModel), ("freegave_online", FreeGaveOnline))
            if name in methods or (name == "ours" and "static" in methods)]


def forecast_metrics(view, means, frame, mask, centre, lpips: LPIPS | None = None) -> dict:
    """Every metric of one forecast (its render and its target Gaussians' ``means``) against
    the observed ``frame``, its target ``mask`` and the target's observed ``centre``."""
    rgb, depth = view.rgb.cpu(), view.depth.cpu()
    values = {"psnr": metrics.psnr(rgb, frame.rgb), "ssim": metrics.ssim(rgb, frame.rgb),
              "logrmse": metrics.log_rmse(depth, frame.depth), "target_psnr": metrics.psnr(rgb, frame.rgb, mask),
              "traj_err": metrics.traj_err(metrics.target_centre(means.cpu()), centre)}
    if lpips is not None:
        values["lpips"] = float(lpips(rgb.clamp(0, 1), frame.rgb).mean())
    return values


def evaluate_stream(stream: Stream, settings: EvalSettings, figure_dir: Path | None = None,
                    progress: tqdm | None = None) -> EpisodeResult:
    """Run every selected method over one stream; with ``figure_dir``, also write the
    episode's ``future_frames.png`` and ``velocity.png`` there."""
    from physmani_ms.world_model import report

    cfg = preset(settings.preset, compile=settings.compile)
    lpips = LPIPS.from_file(settings.lpips_weights) if settings.lpips_weights else None
    result = EpisodeResult(stream.seed, stream.dt)
    prepared = [resample(f, cfg.image_size) for f in stream.frames]
    masks = [f.segmentation == stream.target_id for f in prepared]
    centres = [metrics.target_centre(f.backproject(m)[0]) for f, m in zip(prepared, masks)]
    last = len(prepared) - 1
    fig_k = last - settings.horizon  # the latest frame with every horizon observed
    shown = [h for h in REPORT_HORIZONS if h <= settings.horizon]
    fig_views: dict[str, list] = {"ground truth": [prepared[fig_k + h].rgb[0] for h in shown]}

    if "const_vel" in settings.methods:
        for k in range(1, last):
            velocity = (centres[k] - centres[k - 1]) / stream.dt
            for h in range(1, min(settings.horizon, last - k) + 1):
                predicted = centres[k] + velocity * h * stream.dt
                result.add("const_vel", h, {"traj_err": metrics.traj_err(predicted, centres[k + h])})

    for name, cls in fitted_models(settings.methods):
        model = cls(cfg)
        model.fit_canonical(stream.frames[0])
        target = model.gaussians.labels == stream.target_id
        ms, over_time, still_over_time = [], [], []
        for k in range(1, last):
            ms.append(model.update(stream.frames[k], k * stream.dt).ms)
            horizons = range(1, min(settings.horizon, last - k) + 1)
            forecasts = model.predict(len(horizons), stream.dt)
            now = model.current()
            still = model.render(now) if "static" in settings.methods and name == "ours" else None
            psnrs, still_psnrs = [], []
            for h in horizons:
                view = model.render(forecasts[h - 1])
                observed = prepared[k + h], masks[k + h], centres[k + h]
                values = forecast_metrics(view, forecasts[h - 1].means[target], *observed, lpips)
                psnrs.append(values["psnr"])
                if name in settings.methods:
                    result.add(name, h, values)
                if still is not None:
                    values = forecast_metrics(still, now.means[target], *observed, lpips)
                    result.add("static", h, values)
                    still_psnrs.append(values["psnr"])
                if k == fig_k and h in shown:
                    fig_views.setdefault(name, []).append(view.rgb[0].cpu())
                    if still is not None:
                        fig_views.setdefault("static", []).append(still.rgb[0].cpu())
            over_time.append(sum(psnrs) / len(psnrs))
            if still_psnrs:
                still_over_time.append(sum(still_psnrs) / len(still_psnrs))
            if figure_dir is not None and k == fig_k and name == "ours":
                report.velocity_png(figure_dir / "velocity.png", model, stream.env_id, k * stream.dt)
            if progress is not None:
                progress.update(1)
        if name in settings.methods:
            result.ms[name] = ms
            result.psnr_over_time[name] = over_time
        if still_over_time:
            result.psnr_over_time["static"] = still_over_time
    if figure_dir is not None:
        outline = [masks[fig_k + h][0] for h in shown]
        report.future_frames_png(figure_dir / "future_frames.png", fig_views, outline, shown, stream.env_id,
                                 fig_k * stream.dt, stream.dt)
    return result


def _nanmean(values: list[float]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def aggregate(settings: EvalSettings, episodes: list[EpisodeResult]) -> dict:
    """The run's JSON: ``{"methods": {NAME: {"h1": {METRIC: value}, ..., "ms_per_update"}}}``
    plus the settings, the LPIPS note and episode 0's ``psnr_over_time``."""
    methods = {}
    for name in settings.methods:
        entry = {}
        for h in REPORT_HORIZONS:
            if h > settings.horizon:
                continue
            per_metric: dict[str, list] = {}
            for ep in episodes:
                for metric, values in ep.samples.get(name, {}).get(str(h), {}).items():
                    per_metric.setdefault(metric, []).extend(values)
            entry[f"h{h}"] = {m: _nanmean(v) for m, v in per_metric.items()}
        times = [t for ep in episodes for t in ep.ms.get(name, [])]
        if times:
            entry["ms_per_update"] = sum(times) / len(times)
        methods[name] = entry
    return {
        "env_id": settings.env_id, "preset": settings.preset, "seeds": [ep.seed for ep in episodes],
        "frames_per_episode": settings.frames, "horizon": settings.horizon, "dt": episodes[0].dt,
        "lpips": f"computed with {settings.lpips_weights}" if settings.lpips_weights else LPIPS_NOTE,
        "methods": methods,
        "psnr_over_time": episodes[0].psnr_over_time,
    }


def run_wm_eval(settings: EvalSettings, json_path: Path, progress: bool = True) -> dict:
    """Evaluate, resuming from finished episodes under ``<json dir>/episodes``, and write the
    JSON, its Markdown table and the figures beside ``json_path``."""
    from physmani_ms.world_model import report

    settings.validate()
    if settings.lpips_weights:
        LPIPS.from_file(settings.lpips_weights)  # a bad file fails now, not after the first episode
    out = json_path.parent
    key = {k: v for k, v in asdict(settings).items() if k not in ("episodes", "seed")}
    key["methods"] = list(key["methods"])
    fitted = len(fitted_models(settings.methods))
    bar = tqdm(total=settings.episodes * fitted * (settings.frames - 2), desc=f"wm-eval {settings.env_id}",
               disable=not progress, unit="update")
    episodes = []
    for i in range(settings.episodes):
        seed = settings.seed + i
        cache = out / "episodes" / f"{settings.env_id}_seed{seed}.json"
        if cache.exists():
            saved = json.loads(cache.read_text())
            if saved.get("settings") == key:
                episodes.append(EpisodeResult(**saved["result"]))
                bar.update(fitted * (settings.frames - 2))
                continue
        stream = record_stream(settings.env_id, seed, settings.frames)
        result = evaluate_stream(stream, settings, figure_dir=out if i == 0 else None, progress=bar)
        write_text_atomic(cache, json.dumps({"settings": key, "result": asdict(result)}))
        episodes.append(result)
    bar.close()
    summary = aggregate(settings, episodes)
    write_text_atomic(json_path, json.dumps(summary, indent=2))
    write_text_atomic(json_path.with_suffix(".md"), report.markdown_table(summary))
    report.psnr_over_time_png(out / "psnr_over_time.png", summary)
    return summary

