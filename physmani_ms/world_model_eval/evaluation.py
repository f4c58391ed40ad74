"""``physmani-ms wm-eval``: online future-frame forecasting on PhysMani streams (paper Table 2).

For every task and episode (seeds S, S+1, ...) a stream of ``frames`` four-camera frames is
recorded (:mod:`streams`; by default the task's expert, rendered as ManiSkill point clouds),
with the simulator's body poses. Each method starts on frame 0; then, at every frame k >= 1, it
observes frame k and forecasts k+1 ... k+horizon, and every forecast is scored against frame
k+h at the model's resolution. The parts, each in one place:

- **methods** (``FORECASTERS``, each a :class:`Forecaster`): ``ours`` (:class:`WorldModel`),
  ``ours_action`` (ours' updates forecast given the robot's plan, the forward kinematics of the
  expert's next actions, :func:`streams.robot_plans`), ``static`` (ours' current reconstruction
  held still, no fitting of its own), ``const_vel`` (the target's observed, segmented centroid
  extrapolated at its finite-difference velocity between frames k-1 and k), ``freegave_online``
  (:class:`FreeGaveOnline`) and ``ours_field`` (ours' own updates forecast through f_vel, the
  paper's forecast, where ``ours`` moves each body on at the rigid velocity of its own track);
- **truth** (:class:`EpisodeTruth`): the points a method predicts (a model's target Gaussians;
  for ``const_vel`` the target's pixels of frame 0) are attached to the target's body at frame 0
  (:mod:`ground_truth`), so their true positions at any frame are known;
- **metrics** (:func:`score`): ``traj_err`` (distance of the predicted and true centroids of the
  same points), ``track_err`` (mean distance of each point to its own truth), and, for rendered
  forecasts, PSNR, SSIM, depth logRMSE and target PSNR (:mod:`metrics`), LPIPS only with a local
  weights file (``lpips_weights``, the output says it was skipped otherwise). Horizon 0 is the
  method's current state after each update: its tracking;
- **figures** (:class:`Figures`): ``future_frames.png`` and ``velocity.png`` of episode 0.

Each episode's raw figures are written to ``<out>/episodes/<env_id>_seed<S>.json`` when it ends
and reused by a rerun with the same settings, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import torch
from tqdm import tqdm

from physmani_ms.atomic_io import write_text_atomic
from physmani_ms.tasks import check_env_ids
from physmani_ms.world_model.config import WorldModelConfig, world_model_config
from physmani_ms.world_model.gaussians import resample
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.rasterizer import Render
from physmani_ms.world_model.velocity_field import velocity
from physmani_ms.world_model_eval import ground_truth, metrics
from physmani_ms.world_model_eval.freegave import FreeGaveOnline
from physmani_ms.world_model_eval.lpips import LPIPS
from physmani_ms.world_model_eval.streams import PLAN_STEPS, STREAM_KINDS, Stream, record_stream, robot_plans

METHODS = ("ours", "ours_action", "static", "const_vel", "freegave_online", "ours_field")
REPORT_HORIZONS = (1, 5, 10)
IMAGE_METRICS = ("psnr", "ssim", "logrmse", "target_psnr")
LPIPS_NOTE = "skipped: no --lpips-weights file given (its backbone weights cannot be fetched offline, docs/background.md Sec. 2)"


def default_methods(stream: str) -> tuple[str, ...]:
    """Every method that a stream of kind ``stream`` allows: ``ours_action`` needs the expert's actions."""
    return METHODS if stream == "expert" else tuple(m for m in METHODS if m != "ours_action")


@dataclass
class WorldModelEvalSettings:
    env_ids: tuple[str, ...] = ("PhysManiPickCube-v1",)
    episodes: int = 3
    seed: int = 0
    horizon: int = 10
    preset: str = "small"
    frames: int = 60  # per episode: frame 0 for the canonical fit, then one update per frame
    methods: tuple[str, ...] = METHODS
    compile: bool = False
    lpips_weights: str | None = None  # an lpips.LPIPS(net="alex") state dict, see world_model_eval/lpips.py
    stream: str = "expert"
    overrides: dict = field(default_factory=dict)  # WorldModelConfig settings over the preset's, by dotted path

    def validate(self) -> None:
        check_env_ids(list(self.env_ids))
        self.config()
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method {bad[0]!r}; allowed: {', '.join(METHODS)}")
        if self.stream not in STREAM_KINDS:
            raise ValueError(f"unknown stream {self.stream!r}; allowed: {', '.join(STREAM_KINDS)}")
        if self.episodes < 1 or self.horizon < 1:
            raise ValueError(f"episodes ({self.episodes}) and horizon ({self.horizon}) must be >= 1")
        if "ours_action" in self.methods and (self.stream != "expert" or self.horizon > PLAN_STEPS):
            raise ValueError(f"method 'ours_action' needs the expert's actions over the horizon; allowed with stream "
                             f"'expert' and horizon <= {PLAN_STEPS}, not {self.stream!r} and {self.horizon}")
        if self.frames < self.horizon + 2:
            raise ValueError(f"frames={self.frames} must be at least horizon + 2 = {self.horizon + 2}")

    def config(self) -> WorldModelConfig:
        return world_model_config(self.preset, {"compile": self.compile, **self.overrides})


@dataclass
class EpisodeResult:
    """Raw figures of one episode (frames ``dt`` s apart): ``samples[method][h][metric]``
    lists over frames k (h = 0: the state after the update at k), ``ms[method]`` per update,
    ``collapses[method]`` the ids recovered from a static-slot collapse, ``relocations[method]``
    those moved back onto their points without one, ``psnr_over_time[method]``
    the mean PSNR over horizons per k; ``still_drift[method]`` and ``still_speed[method]`` per
    update, over the bodies that the simulator never moves (``Stream.still_ids``): the largest of
    their Gaussians' mean distances from their canonical places (m) and the mean speed of their
    Gaussians' velocities (m/s; ``WorldModel.velocity_components``, zero where the model holds
    them still)."""

    seed: int
    dt: float
    samples: dict = field(default_factory=dict)
    ms: dict = field(default_factory=dict)
    collapses: dict = field(default_factory=dict)
    relocations: dict = field(default_factory=dict)
    psnr_over_time: dict = field(default_factory=dict)
    still_drift: dict = field(default_factory=dict)
    still_speed: dict = field(default_factory=dict)

    def add(self, method: str, h: int, values: dict) -> None:
        per_h = self.samples.setdefault(method, {}).setdefault(str(h), {})
        for name, value in values.items():
            per_h.setdefault(name, []).append(value)


# ---- truth --------------------------------------------------------------------------------
class EpisodeTruth:
    """What was observed and what was true in one stream, at the models' resolution."""

    def __init__(self, stream: Stream, image_size: int | None):
        self.stream = stream
        self.frames = [resample(f, image_size) for f in stream.frames]
        self.masks = [f.segmentation == stream.target_id for f in self.frames]
        self.target_points = [f.backproject(m)[0] for f, m in zip(self.frames, self.masks)]
        self.observed_centres = [metrics.target_centre(p) for p in self.target_points]

    def __len__(self) -> int:
        return len(self.frames)

    def attach(self, points: torch.Tensor, labels: torch.Tensor) -> "Attached":
        """``points`` [M, 3] with segmentation ``labels`` [M], seen at frame 0, on their bodies."""
        return Attached(self, ground_truth.BodyAttachment(points, self.stream.body_poses(0, labels)), labels)


class Attached(NamedTuple):
    truth: EpisodeTruth
    attachment: ground_truth.BodyAttachment
    labels: torch.Tensor

    def at(self, k: int) -> torch.Tensor:
        """[M, 3] the points' true positions at frame k."""
        return self.attachment.at(self.truth.stream.body_poses(k, self.labels))


class Prediction(NamedTuple):
    """A method's estimate of the target at some frame: ``points`` [M, 3] predicted positions of
    points whose truth is ``true`` [M, 3] (for a centre-only method, [1, 3] centroids, so that
    ``track_err`` is not defined), and its render where it has one."""

    points: torch.Tensor
    true: torch.Tensor
    view: Render | None = None
    centre_only: bool = False


# ---- metrics ------------------------------------------------------------------------------
def score(prediction: Prediction, truth: EpisodeTruth, j: int, lpips: LPIPS | None = None) -> dict:
    """Every metric of ``prediction`` against frame ``j``."""
    values = {"traj_err": ground_truth.traj_err(prediction.points, prediction.true)}
    if not prediction.centre_only:
        values["track_err"] = ground_truth.track_err(prediction.points, prediction.true)
    if prediction.view is not None:
        frame, mask = truth.frames[j], truth.masks[j]
        rgb, depth = prediction.view.rgb.cpu(), prediction.view.depth.cpu()
        values.update(psnr=metrics.psnr(rgb, frame.rgb), ssim=metrics.ssim(rgb, frame.rgb),
                      logrmse=metrics.log_rmse(depth, frame.depth), target_psnr=metrics.psnr(rgb, frame.rgb, mask))
        if lpips is not None:
            values["lpips"] = float(lpips(rgb.clamp(0, 1), frame.rgb).mean())
    return values


# ---- methods ------------------------------------------------------------------------------
class Forecaster:
    """One method. :meth:`start` sees frame 0; :meth:`observe` frame k (k >= 1), after which
    :meth:`now` is its current estimate (None: it has none) and :meth:`forecast` its forecasts
    at k+1 ... k+horizons."""

    fitted = False  # has an update of its own (timed, and counted by the progress bar)

    def __init__(self, name: str):
        self.name, self.ms, self.collapsed, self.relocated = name, [], [], []
        self.still_drift, self.still_speed = [], []

    def start(self, truth: EpisodeTruth, config: WorldModelConfig) -> None:
        self.truth = truth

    def observe(self, k: int) -> None:
        pass

    def now(self, k: int) -> Prediction | None:
        return None

    def forecast(self, k: int, horizons: int) -> list[Prediction]:
        raise NotImplementedError


class ModelForecaster(Forecaster):
    """A fitted world model (``ours``, ``freegave_online``): its target Gaussians, rendered."""

    fitted = True

    def __init__(self, name: str, cls: type[WorldModel]):
        super().__init__(name)
        self.cls = cls

    def start(self, truth: EpisodeTruth, config: WorldModelConfig) -> None:
        super().start(truth, config)
        self.model = self.cls(config)
        self.model.fit_canonical(truth.stream.frames[0], truth.stream.known_poses(0, self.model.config))
        g = self.model.gaussians
        self.target = g.labels == truth.stream.target_id
        self.attached = truth.attach(g.means[self.target].detach().cpu(), g.labels[self.target].cpu())
        labels = g.labels.cpu()
        self.still = [labels == i for i in truth.stream.still_ids().tolist() if bool((labels == i).any())]
        self.any_still = torch.stack(self.still).any(0) if self.still else None

    def observe(self, k: int) -> None:
        stream = self.truth.stream
        report = self.model.update(stream.frames[k], k * stream.dt, stream.known_poses(k, self.model.config))
        self.ms.append(report.ms)
        self.collapsed.extend(report.collapsed)
        self.relocated.extend(report.relocated)
        if self.still:
            g, components = (x.detach().cpu() for x in self.model.velocity_components())
            drift = torch.linalg.norm(g - self.model.canonical_means.cpu(), dim=-1)
            speed = torch.linalg.norm(velocity(components, g), dim=-1)
            self.still_drift.append(max(float(drift[m].mean()) for m in self.still))
            self.still_speed.append(float(speed[self.any_still].mean()))

    def now(self, k: int) -> Prediction:
        return Prediction(self.model.current().means[self.target].cpu(), self.attached.at(k))

    def forecast(self, k: int, horizons: int, velocity: str | None = None, robot=None) -> list[Prediction]:
        """Its forecasts, by ``velocity`` and given the robot's plan ``robot``
        (:meth:`WorldModel.predict`; default: the config's velocity, no plan)."""
        return [Prediction(f.means[self.target].cpu(), self.attached.at(k + h), self.model.render(f))
                for h, f in enumerate(self.model.predict(horizons, self.truth.stream.dt, velocity, robot), start=1)]


class StaticForecaster(Forecaster):
    """``ours``' current reconstruction held still at every horizon."""

    def __init__(self, name: str, ours: ModelForecaster):
        super().__init__(name)
        self.ours = ours

    def forecast(self, k: int, horizons: int) -> list[Prediction]:
        still, now = self.ours.model.render(), self.ours.now(k).points
        return [Prediction(now, self.ours.attached.at(k + h), still) for h in range(1, horizons + 1)]


class FieldForecaster(Forecaster):
    """``ours``' own updates forecast through f_vel at the future times (``predict(velocity="field")``,
    the paper's forecast), beside ``ours``' default, each body's own track: what f_vel's
    forecast adds over, or loses against, that track on the same updates."""

    def __init__(self, name: str, ours: ModelForecaster):
        super().__init__(name)
        self.ours = ours

    def forecast(self, k: int, horizons: int) -> list[Prediction]:
        return self.ours.forecast(k, horizons, velocity="field")


class ActionForecaster(Forecaster):
    """``ours``' own updates forecast given the robot's plan, the forward kinematics of the
    expert's next targets with the joint PD's lag (:func:`robot_plans`): the links, and what the
    model sees riding on them, follow the plan; the rest of the scene is ``ours``' forecast."""

    def __init__(self, name: str, ours: ModelForecaster):
        super().__init__(name)
        self.ours = ours

    def start(self, truth: EpisodeTruth, config: WorldModelConfig) -> None:
        super().start(truth, config)
        self.plans = robot_plans(truth.stream, PLAN_STEPS)

    def forecast(self, k: int, horizons: int) -> list[Prediction]:
        plan = {link: poses[:horizons + 1] for link, poses in self.plans[k].items()}
        return self.ours.forecast(k, horizons, robot=plan)


class ConstVelForecaster(Forecaster):
    """The target's observed centroid, extrapolated at its velocity between frames k-1 and k.
    Scored on frame 0's target pixels: their true centroid at frame 0 plus the observed
    centroid's displacement since frame 0 is its estimate of their centroid."""

    def start(self, truth: EpisodeTruth, config: WorldModelConfig) -> None:
        super().start(truth, config)
        points = truth.target_points[0]
        self.attached = truth.attach(points, torch.full((len(points),), truth.stream.target_id))

    def _centre(self, k: int, h: int) -> Prediction:
        c, dt = self.truth.observed_centres, self.truth.stream.dt
        estimate = self.attached.at(0).mean(0) + c[k] - c[0] + (c[k] - c[k - 1]) * h
        return Prediction(estimate[None], self.attached.at(k + h).mean(0)[None], centre_only=True)

    def now(self, k: int) -> Prediction:
        return self._centre(k, 0)

    def forecast(self, k: int, horizons: int) -> list[Prediction]:
        return [self._centre(k, h) for h in range(1, horizons + 1)]


def forecasters(methods) -> list[Forecaster]:
    """The methods of a run, in the order they must step (``ours_action``, ``static`` and
    ``ours_field`` read ``ours``' model, which runs, unscored, when only they are asked for)."""
    out: list[Forecaster] = []
    if {"ours", "ours_action", "static", "ours_field"} & set(methods):
        ours = ModelForecaster("ours", WorldModel)
        out.append(ours)
        if "ours_action" in methods:
            out.append(ActionForecaster("ours_action", ours))
        if "static" in methods:
            out.append(StaticForecaster("static", ours))
        if "ours_field" in methods:
            out.append(FieldForecaster("ours_field", ours))
    if "const_vel" in methods:
        out.append(ConstVelForecaster("const_vel"))
    if "freegave_online" in methods:
        out.append(ModelForecaster("freegave_online", FreeGaveOnline))
    return out


# ---- figures ------------------------------------------------------------------------------
class Figures:
    """Episode 0's ``future_frames.png`` (front camera, each rendered method at +1/+5/+10 from
    frame ``k``, the latest with every horizon observed) and ours' ``velocity.png`` there."""

    def __init__(self, out: Path, truth: EpisodeTruth, horizon: int):
        self.out, self.truth = out, truth
        self.k = len(truth) - 1 - horizon
        self.shown = [h for h in REPORT_HORIZONS if h <= horizon]
        self.views = {"ground truth": [truth.frames[self.k + h].rgb[0] for h in self.shown]}

    def collect(self, method: Forecaster, k: int, forecasts: list[Prediction]) -> None:
        if k != self.k or forecasts[0].view is None:
            return
        self.views[method.name] = [forecasts[h - 1].view.rgb[0].cpu() for h in self.shown]
        if method.name == "ours":
            from physmani_ms.world_model_eval import report

            report.velocity_png(self.out / "velocity.png", method.model, self.truth.stream.env_id, k * self.truth.stream.dt)

    def write(self) -> None:
        from physmani_ms.world_model_eval import report

        stream = self.truth.stream
        report.future_frames_png(self.out / "future_frames.png", self.views, [self.truth.masks[self.k + h][0] for h in self.shown],
                                 self.shown, stream.env_id, self.k * stream.dt, stream.dt)


def evaluate_stream(stream: Stream, settings: WorldModelEvalSettings, figure_dir: Path | None = None,
                    progress: tqdm | None = None) -> EpisodeResult:
    """Run every selected method over one stream; with ``figure_dir``, also write the
    episode's figures there."""
    cfg = settings.config()
    lpips = LPIPS.from_file(settings.lpips_weights) if settings.lpips_weights else None
    truth = EpisodeTruth(stream, cfg.image_size)
    figures = Figures(figure_dir, truth, settings.horizon) if figure_dir is not None else None
    result = EpisodeResult(stream.seed, stream.dt)
    methods = forecasters(settings.methods)
    for method in methods:
        method.start(truth, cfg)
    last = len(truth) - 1
    for k in range(1, last):
        horizons = min(settings.horizon, last - k)
        for method in methods:
            method.observe(k)
            scored = method.name in settings.methods
            if scored and (now := method.now(k)) is not None:
                result.add(method.name, 0, score(now, truth, k))
            forecasts = method.forecast(k, horizons)
            psnrs = []
            for h, prediction in enumerate(forecasts, start=1):
                values = score(prediction, truth, k + h, lpips)
                if scored:
                    result.add(method.name, h, values)
                if "psnr" in values:
                    psnrs.append(values["psnr"])
            if scored and psnrs:
                result.psnr_over_time.setdefault(method.name, []).append(sum(psnrs) / len(psnrs))
            if figures is not None and scored:
                figures.collect(method, k, forecasts)
            if progress is not None and method.fitted:
                progress.update(1)
    for method in methods:
        if method.name in settings.methods and method.fitted:
            result.ms[method.name] = method.ms
            result.collapses[method.name] = method.collapsed
            result.relocations[method.name] = method.relocated
            result.still_drift[method.name] = method.still_drift
            result.still_speed[method.name] = method.still_speed
    if figures is not None:
        figures.write()
    return result


# ---- aggregation and the job --------------------------------------------------------------
def _nanmean(values: list[float]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def aggregate(settings: WorldModelEvalSettings, env_id: str, episodes: list[EpisodeResult]) -> dict:
    """One task's summary: ``{"methods": {NAME: {"h0": {...}, "h1": {METRIC: value}, ...,
    "ms_per_update", "collapses", "relocations", "still_drift_max_cm", "still_drift_end_cm",
    "still_speed_cm_s"}}}`` (``h0``: tracking after each update, with its worst
    ``traj_err_max``) plus the settings, the LPIPS note and episode 0's ``psnr_over_time``."""
    methods = {}
    for name in settings.methods:
        entry = {}
        for h in (0, *REPORT_HORIZONS):
            if h > settings.horizon:
                continue
            per_metric: dict[str, list] = {}
            for ep in episodes:
                for metric, values in ep.samples.get(name, {}).get(str(h), {}).items():
                    per_metric.setdefault(metric, []).extend(values)
            if per_metric:
                entry[f"h{h}"] = {m: _nanmean(v) for m, v in per_metric.items()}
                finite = [v for v in per_metric["traj_err"] if math.isfinite(v)]
                if h == 0 and finite:
                    entry["h0"]["traj_err_max"] = max(finite)
        times = [t for ep in episodes for t in ep.ms.get(name, [])]
        if times:
            entry["ms_per_update"] = sum(times) / len(times)
            entry["collapses"] = sum(len(ep.collapses.get(name, [])) for ep in episodes)
            entry["relocations"] = sum(len(ep.relocations.get(name, [])) for ep in episodes)
        drifts = [d for ep in episodes for d in ep.still_drift.get(name, [])]
        if drifts:
            entry["still_drift_max_cm"] = 100 * max(drifts)
            entry["still_drift_end_cm"] = 100 * max(ep.still_drift[name][-1] for ep in episodes if ep.still_drift.get(name))
            speeds = [v for ep in episodes for v in ep.still_speed.get(name, [])]
            entry["still_speed_cm_s"] = 100 * sum(speeds) / len(speeds)
        methods[name] = entry
    return {
        "env_id": env_id, "preset": settings.preset, "overrides": settings.overrides, "stream": settings.stream,
        "seeds": [ep.seed for ep in episodes], "frames_per_episode": settings.frames, "horizon": settings.horizon,
        "dt": episodes[0].dt,
        "lpips": f"computed with {settings.lpips_weights}" if settings.lpips_weights else LPIPS_NOTE,
        "methods": methods,
        "psnr_over_time": episodes[0].psnr_over_time,
    }


def _cache_key(settings: WorldModelEvalSettings) -> dict:
    """What an episode's result depends on: the settings and the world-model config they resolve
    to (so that a changed default is not read back from an older run's cache)."""
    key = {k: v for k, v in asdict(settings).items() if k not in ("episodes", "seed", "env_ids")}
    key["methods"] = list(key["methods"])
    key["config"] = asdict(settings.config())
    return key


def cached_episodes(settings: WorldModelEvalSettings, env_id: str, stream_of: Callable[[int], Stream], cache_dir: Path,
                    figure_dir: Path | None, bar: tqdm) -> list[EpisodeResult]:
    """Episodes ``settings.seed``, +1, ... of ``env_id``: each read back from
    ``<cache_dir>/<env_id>_seed<S>.json`` if that holds these settings, else evaluated on
    ``stream_of(seed)`` and written there when it ends, so that an interrupted run resumes; the
    first episode's figures go to ``figure_dir`` (None: none). ``bar`` counts updates."""
    key = _cache_key(settings)
    fitted = sum(m.fitted for m in forecasters(settings.methods))
    episodes = []
    for i in range(settings.episodes):
        seed = settings.seed + i
        cache = cache_dir / f"{env_id}_seed{seed}.json"
        if cache.exists():
            saved = json.loads(cache.read_text())
            if saved.get("settings") == key:
                episodes.append(EpisodeResult(**saved["result"]))
                bar.update(fitted * (settings.frames - 2))
                continue
        if figure_dir is not None and i == 0:
            figure_dir.mkdir(parents=True, exist_ok=True)
        result = evaluate_stream(stream_of(seed), settings, figure_dir=figure_dir if i == 0 else None, progress=bar)
        write_text_atomic(cache, json.dumps({"settings": key, "result": asdict(result)}))
        episodes.append(result)
    return episodes


def evaluate_task(settings: WorldModelEvalSettings, env_id: str, out: Path, bar: tqdm) -> dict:
    """One task's episodes (resumed from ``<out>/../episodes``), figures in ``out``."""
    episodes = cached_episodes(settings, env_id, lambda seed: record_stream(env_id, seed, settings.frames, settings.stream),
                               out.parent / "episodes", out, bar)
    summary = aggregate(settings, env_id, episodes)
    from physmani_ms.world_model_eval import report

    out.mkdir(parents=True, exist_ok=True)
    report.psnr_over_time_png(out / "psnr_over_time.png", summary)
    return summary


def run_wm_eval(settings: WorldModelEvalSettings, json_path: Path, progress: bool = True) -> dict:
    """Evaluate every task, resuming from finished episodes under ``<json dir>/episodes``, and
    write the JSON ``{"tasks": {ENV_ID: summary}}``, its Markdown Table 2 beside it, and each
    task's figures in ``<json dir>/<ENV_ID>/``."""
    from physmani_ms.world_model_eval import report

    settings.validate()
    if settings.lpips_weights:
        LPIPS.from_file(settings.lpips_weights)  # a bad file fails now, not after the first episode
    out = json_path.parent
    fitted = sum(m.fitted for m in forecasters(settings.methods))
    bar = tqdm(total=len(settings.env_ids) * settings.episodes * fitted * (settings.frames - 2), desc="wm-eval",
               disable=not progress, unit="update")
    tasks = {}
    for env_id in settings.env_ids:
        bar.set_description(f"wm-eval {env_id}")
        tasks[env_id] = evaluate_task(settings, env_id, out / env_id, bar)
    bar.close()
    combined = {"tasks": tasks}
    write_text_atomic(json_path, json.dumps(combined, indent=2))
    write_text_atomic(json_path.with_suffix(".md"), report.forecast_table(combined))
    return combined
