"""``physmani-ms <verb>``: a thin tyro CLI over the library. Bad input exits 2 with one line."""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from physmani_ms.eval.settings import EvalSettings

WORLD_MODEL_PRESET_HELP = "The world model's preset: small (CPU-sized default) or paper."
WORLD_MODEL_SET_HELP = ("World-model settings over the preset, KEY=VALUE by dotted path with JSON values, "
                        "e.g. update.velocity_iters=50 recovery.relocate_error=0 (docs/world_model.md lists them).")


@dataclass
class Tasks:
    """List the registered PhysMani env ids, one line each."""


@dataclass
class Demo:
    """Render a PNG contact sheet (reset frame and after 1 s) and an MP4 per task."""

    out: Path = Path("outputs/demo")
    """Output folder: contact_sheet.png, frames/<env_id>.png, videos/<env_id>.mp4."""
    env_ids: tuple[str, ...] = ()
    """Env ids to show; empty means every registered PhysMani task."""
    seed: int = 0
    video_seconds: float = 2.0
    size: int = 256
    """Side in pixels of each rendered frame."""


@dataclass
class WmEval:
    """Stream episodes of tasks through the world model and the baselines; forecast 1..horizon
    steps ahead at every frame and score against the simulator's truth; write JSON, a Markdown
    Table 2 across the tasks and PNG figures per task."""

    env_ids: tuple[str, ...] = ("PhysManiPickCube-v1",)
    all_tasks: bool = False
    """Evaluate every task (ignores --env-ids)."""
    episodes: int = 3
    """Episodes per task, with seeds seed, seed+1, ..."""
    seed: int = 0
    horizon: int = 10
    """Forecast steps (50 ms each)."""
    world_model_preset: Annotated[str, tyro.conf.arg(aliases=("--preset",), help=WORLD_MODEL_PRESET_HELP)] = "small"
    world_model_set: Annotated[tuple[str, ...], tyro.conf.arg(aliases=("--set",), help=WORLD_MODEL_SET_HELP)] = ()
    frames: int = 60
    """Frames streamed per episode (60 = 3 s)."""
    stream: str = "expert"
    """expert (the task's expert, rendered as ManiSkill point clouds) or scripted (an arm sway)."""
    methods: tuple[str, ...] = ()
    """Of ours, ours_action, static, const_vel, freegave_online, ours_field; default: every one
    the stream allows (ours_action needs the expert's actions: expert streams)."""
    compile: bool = False
    """torch.compile the fixed-shape part of each iteration (CUDA graphs on CUDA)."""
    json: Path = Path("outputs/wm_eval/wm_eval.json")
    """Output JSON; the .md table, per-task figures and per-episode results go beside it."""
    lpips_weights: Path | None = None
    """A local lpips.LPIPS(net='alex') state-dict file; without it LPIPS is skipped (and said so)."""


@dataclass
class Expert:
    """Run a task's scripted expert on exactly the given seeds; print a table, write JSON."""

    env_id: str = "PhysManiPickCube-v1"
    seeds: str = "0-99"
    """Seeds: 'A-B' (inclusive), 'A,B,C' or a mix."""
    json: Path | None = None
    """Output JSON {env_id, episodes: [{seed, success, steps, wall_s, failure}], success_rate}."""


@dataclass(frozen=True)
class Eval(EvalSettings):
    """Closed-loop evaluation of a policy over tasks and seeds: per-episode JSON records (a killed
    run resumes), a summary JSON and a Markdown success table."""

    all_tasks: bool = False
    """Evaluate every task (ignores --env-ids)."""
    json: Path = Path("outputs/eval/eval.json")
    """Summary JSON; the .md table, <stem>_episodes/ and <stem>_videos/ go beside it."""


@dataclass
class EvalMerge:
    """Join the summary JSONs of eval shards, or of one policy's runs on other env ids and seeds,
    into one summary JSON and Markdown table."""

    inputs: tyro.conf.Positional[tuple[Path, ...]]
    json: Path = Path("outputs/eval/merged.json")


@dataclass
class EvalCheckpoints:
    """The paper's protocol over one policy's checkpoints: per task, mean +- std of the success
    rate over the best 3 (by mean success) of the last 5, from their eval summary JSONs."""

    inputs: tyro.conf.Positional[tuple[Path, ...]]
    """Summary JSONs of physmani-ms eval, one per checkpoint, oldest first."""
    best: int = 3
    last: int = 5
    json: Path = Path("outputs/eval/checkpoints.json")


@dataclass
class EvalCompare:
    """Two policies' closed-loop success on the seeds both ran, paired: per task and over all, the
    difference A - B with its 95% interval (Newcombe's, for paired proportions)."""

    a: tyro.conf.Positional[Path]
    """Policy A's eval summary JSON."""
    b: tyro.conf.Positional[Path]
    """Policy B's eval summary JSON."""
    json: Path = Path("outputs/eval/compare.json")
    """The comparison JSON; its Markdown table goes beside it (.md)."""


@dataclass
class VideoStrip:
    """A frame strip of episode videos (eval --video's MP4s): one row per video, frames evenly
    spaced over the episode, as one PNG."""

    videos: tyro.conf.Positional[tuple[Path, ...]]
    out: Path = Path("outputs/eval/strip.png")
    frames: int = 8
    """Frames per row, the first and the last included."""
    labels: tuple[str, ...] = ()
    """A title per row (default: the file names)."""


@dataclass
class Train:
    """Train the timed-action policy on demo datasets (multi-task); RUN/ gets last.pt, best.pt
    (lowest validation position error), log.json (with the reference predictors' errors on the
    same val samples) and loss.png. --resume continues a killed run."""

    data: Path = Path("outputs/demos")
    """Dataset root (physmani-ms collect --out), with observations.h5 keyframes."""
    env_ids: tuple[str, ...] = ()
    """Tasks to train on; empty means every task in the dataset."""
    preset: str | None = None
    """small (CPU minutes; the default) or paper (3DFA's numbers). Not with --init, whose
    backbone's settings stage 2 takes."""
    dynamics: str = "none"
    """none (the 3DFA backbone alone), or through the future-aware module: world_model (the
    online world model's Gaussians; features cached as wm-features does, computed if missing) or
    oracle (the simulator's velocities)."""
    world_model_preset: Annotated[str, tyro.conf.arg(help="world_model: " + WORLD_MODEL_PRESET_HELP)] = "small"
    world_model_set: Annotated[tuple[str, ...], tyro.conf.arg(help="world_model: " + WORLD_MODEL_SET_HELP)] = ()
    train_episodes: int | None = None
    """Train on the first N train-split episodes per task (default: all)."""
    val_episodes: int | None = None
    """Validate on the first N val-split episodes per task (default: all)."""
    action: str | None = None
    """chunk (the J commanded targets of the next steps; the default) or keypose (the next keypose
    and its step offset)."""
    horizon: int | None = None
    """chunk: J, the waypoints per query (default: the preset's, 16)."""
    head: str | None = None
    """flow (3DFA's rectified flow; the default) or ddpm (3D Diffuser Actor's denoising diffusion)."""
    clip_weights: str | None = None
    """A local OpenAI-format CLIP RN50 checkpoint (RN50.pt): the frozen 2D encoder (default: a
    small ResNet trained from scratch)."""
    clip_vocab: str | None = None
    """CLIP's bpe_simple_vocab_16e6.txt.gz: with --clip-weights, CLIP text for the instruction
    (default: a learned embedding)."""
    init: Path | None = None
    """Stage 2: start from this stage-1 (dynamics none) checkpoint, inherited weights at 0.1x lr.
    Its settings (preset, action, --set) carry over; the flags given here go over them."""
    steps: int | None = None
    """Override the preset's step count (with --init, the backbone's: the paper trains each stage
    as long)."""
    set: tuple[str, ...] = ()
    """Policy settings over the preset, KEY=VALUE with JSON values (PolicyConfig's fields, e.g.
    lr=3e-4 warmup_steps=100 position_features=true)."""
    out: Path = Path("outputs/train/run")
    resume: bool = False
    extra_data: tuple[Path, ...] = ()
    """More dataset roots whose train splits join --data's, e.g. collect-dagger's --out
    (validation stays on --data's val split)."""


@dataclass
class WmFeatures:
    """Run the online world model over each demo episode's frames (rendered by replaying env
    states) and cache its Gaussians and velocity components at the training keyframes, for
    train --dynamics world_model. One file per episode, written atomically: resumable."""

    data: Path = Path("outputs/demos")
    env_ids: tuple[str, ...] = ()
    """Tasks; empty means every task in the dataset."""
    world_model_preset: Annotated[str, tyro.conf.arg(help=WORLD_MODEL_PRESET_HELP)] = "small"
    world_model_set: Annotated[tuple[str, ...], tyro.conf.arg(help=WORLD_MODEL_SET_HELP)] = ()
    splits: tuple[str, ...] = ("train", "val")
    episodes: int | None = None
    """The first N episodes per task of each split (default: all)."""


@dataclass
class Collect:
    """Collect successful expert demos (state mode) as ManiSkill trajectory files with keyposes
    and a 100/20/40 split; then render observations by replaying env states. Resumable."""

    out: Path = Path("outputs/demos")
    """Dataset root; each task goes to OUT/<env_id>/."""
    env_id: str = "PhysManiPickCube-v1"
    all_tasks: bool = False
    """Collect every task (ignores --env-id)."""
    num_success: int = 160
    observations: str = "every:10"
    """Frames to render: every:K (steps 0, K, 2K, ...; every:10 is the loop's query spacing), all
    (every step), keyposes (step 0 + each keypose) or none."""
    start_noise: float | None = None
    """rad: the standard deviation of the arm's start joints about the rest pose (the tasks'
    robot_init_qpos_noise; default theirs, 0.02), for demos that start from spread arm poses."""


@dataclass
class CollectDagger:
    """DAgger data: on each train seed of --data, the policy acts for the first steps, then the
    expert takes over from where it left the arm, and the expert's part is kept as labels
    (data/dagger.py). Resumable; train on it with train --extra-data OUT."""

    policy: Path
    """The policy's checkpoint (physmani-ms train's best.pt)."""
    data: Path = Path("outputs/demos")
    """The base dataset root: its train seeds and start noise."""
    env_id: str = "PhysManiPickCube-v1"
    out: Path = Path("outputs/dagger")
    handover: str = "10-40"
    """Steps 'A-B': the expert takes over at a step drawn uniformly from A ... B per seed."""
    episodes: int | None = None
    """The first N train seeds (default: all)."""
    observations: str = "every:10"
    """Frames to render, as collect's."""


@dataclass
class DatasetInfo:
    """Validate a dataset root and print episodes per task and split, keyposes, frames, size."""

    root: tyro.conf.Positional[Path]
    fix: bool = False
    """First bring older task folders up to date (atomically): rewrite each trajectory.json that
    records the collection's render_backend, which ManiSkill's replay_trajectory cannot convert
    to rendered obs modes, and add the timed labels (commanded TCP targets, gripper commands,
    proprioception per step) from the recorded actions where they are missing."""


@dataclass
class BuildNative:
    """Build the native CPU rasteriser (a C++ extension; needs a C++ compiler, no GPU toolkit) into
    torch's extension cache, or check that the built one is current."""

    verbose: bool = False
    """Show the compiler's commands and output."""


def _tasks(_: Tasks) -> None:
    from physmani_ms.tasks import ALL_ENV_IDS
    from mani_skill.utils.registration import REGISTERED_ENVS

    for env_id in ALL_ENV_IDS:
        spec = REGISTERED_ENVS[env_id]
        summary = (spec.cls.__doc__ or "").split("**Task Description:**")[-1].strip().split(".")[0]
        speed = f"speed x{spec.cls.default_speed_scale:g}"
        print(f"{env_id:<30} {speed:<10} max_steps={spec.max_episode_steps:<4} {' '.join(summary.split())}.")


def _demo(args: Demo) -> None:
    from physmani_ms.showcase import run_showcase

    result = run_showcase(args.out, env_ids=args.env_ids, seed=args.seed,
                          video_seconds=args.video_seconds, size=args.size)
    print(f"contact sheet: {result.contact_sheet}")
    print(f"videos:        {args.out / 'videos'} ({len(result.videos)} files)")


def _wm_eval(args: WmEval) -> None:
    from physmani_ms.config_overrides import parse_overrides
    from physmani_ms.tasks import ALL_ENV_IDS
    from physmani_ms.world_model.config import SET_EXAMPLE
    from physmani_ms.world_model_eval.evaluation import WorldModelEvalSettings, default_methods, run_wm_eval
    from physmani_ms.world_model_eval.report import forecast_table

    settings = WorldModelEvalSettings(
        tuple(ALL_ENV_IDS) if args.all_tasks else tuple(args.env_ids), args.episodes, args.seed, args.horizon,
        args.world_model_preset, args.frames, tuple(args.methods) or default_methods(args.stream), args.compile,
        str(args.lpips_weights) if args.lpips_weights else None, args.stream,
        parse_overrides(args.world_model_set, SET_EXAMPLE))
    summary = run_wm_eval(settings, args.json)
    print(forecast_table(summary))
    print(f"results: {args.json} (+ .md; per task: <env_id>/psnr_over_time.png, future_frames.png, velocity.png)")


def _expert(args: Expert) -> None:
    from physmani_ms.experts.runner import run_expert_job

    run_expert_job(args.env_id, args.seeds, args.json)


def _eval(args: Eval) -> None:
    from physmani_ms.eval.harness import evaluate
    from physmani_ms.eval.report import success_table
    from physmani_ms.tasks import ALL_ENV_IDS

    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(EvalSettings)}
    settings = EvalSettings(**dict(fields, env_ids=tuple(ALL_ENV_IDS) if args.all_tasks else tuple(args.env_ids)))
    print(success_table(evaluate(settings, args.json)))
    print(f"results: {args.json} (+ .md, {args.json.stem}_episodes/)")


def _eval_merge(args: EvalMerge) -> None:
    from physmani_ms.eval.report import merge_summaries, success_table, write_summary

    summary = merge_summaries(list(args.inputs))
    write_summary(summary, args.json)
    print(success_table(summary))


def _eval_checkpoints(args: EvalCheckpoints) -> None:
    from physmani_ms.atomic_io import write_text_atomic
    from physmani_ms.eval.report import best_of_checkpoints, best_of_table

    result = best_of_checkpoints(list(args.inputs), args.best, args.last)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.json, json.dumps(result, indent=2) + "\n")
    write_text_atomic(args.json.with_suffix(".md"), best_of_table(result) + "\n")
    print(best_of_table(result))


def _eval_compare(args: EvalCompare) -> None:
    from physmani_ms.atomic_io import write_text_atomic
    from physmani_ms.eval.report import load_summary, paired_comparison, paired_table

    result = paired_comparison(load_summary(args.a), load_summary(args.b))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.json, json.dumps(result, indent=2) + "\n")
    write_text_atomic(args.json.with_suffix(".md"), paired_table(result) + "\n")
    print(paired_table(result))


def _video_strip(args: VideoStrip) -> None:
    from physmani_ms.eval.frame_strip import frame_strip

    print(f"frame strip: {frame_strip(list(args.videos), args.out, args.frames, list(args.labels) or None)}")


def _train(args: Train) -> None:
    from physmani_ms.config_overrides import apply_overrides, parse_overrides
    from physmani_ms.policy.config import policy_config
    from physmani_ms.policy.train import backbone_config, train
    from physmani_ms.world_model.config import world_model_from_flags

    if args.dynamics != "world_model" and (args.world_model_preset != "small" or args.world_model_set):
        raise ValueError(f"--world-model-preset and --world-model-set apply to --dynamics world_model, not {args.dynamics!r}")
    if args.init is not None and args.preset is not None:
        raise ValueError(f"--preset {args.preset!r} applies to stage 1; stage 2 (--init) takes its backbone's settings")
    fields = dict(dynamics=args.dynamics, world_model=world_model_from_flags(args.world_model_preset, args.world_model_set))
    fields |= {k: getattr(args, k) for k in ("steps", "horizon", "action", "head", "clip_weights", "clip_vocab")
               if getattr(args, k) is not None}
    base = backbone_config(args.init) if args.init is not None else policy_config(args.preset or "small")
    config = apply_overrides(dataclasses.replace(base, **fields), parse_overrides(args.set, "lr=3e-4"))
    config.check()
    log = train(config, args.data, list(args.env_ids), args.out, resume=args.resume,
                init=args.init, episodes=(args.train_episodes, args.val_episodes), extra_data=list(args.extra_data))
    val = log["val"][-1]["loss"] if log["val"] else float("nan")
    print(f"trained {log['train'][-1]['step'] if log['train'] else 0} steps; last val loss {val:.4f}; run: {args.out}")
    if "validation" in log:
        rows = {"best.pt": log["validation"]["policy"], **log["validation"]["references"]}
        print(f"on {log['validation']['policy']['samples']} val samples ({log['validation']['policy']['ms_per_sample']:.0f} "
              "ms per sample for best.pt):")
        for name, e in rows.items():
            print(f"  {name:16s} position {e['position_cm']:6.2f} cm, rotation {e['rotation_deg']:5.1f} deg, "
                  f"openness {100 * e['openness']:3.0f}%")


def _wm_features(args: WmFeatures) -> None:
    from physmani_ms.data.dataset import DemoDataset
    from physmani_ms.policy.config import policy_config
    from physmani_ms.policy.features import cost_table
    from physmani_ms.policy.train import write_features
    from physmani_ms.world_model.config import world_model_from_flags

    config = policy_config("small", dynamics="world_model",
                           world_model=world_model_from_flags(args.world_model_preset, args.world_model_set))
    samples = [s for split in args.splits
               for s in DemoDataset(args.data, split, list(args.env_ids) or None, episodes=args.episodes).samples]
    costs = write_features(config, samples)
    print(f"computed {len(costs)} episodes ({len({s[:2] for s in samples}) - len(costs)} were cached)")
    print(cost_table(sorted({task_dir for task_dir, _, _ in samples}), config.world_model))


def _collect(args: Collect) -> None:
    from physmani_ms.data.collect import collect, collect_all
    from physmani_ms.data.dataset import summary_table, validate_task

    observations = None if args.observations == "none" else args.observations
    if args.all_tasks:
        dirs = collect_all(args.num_success, args.out, observations, start_noise=args.start_noise)
    else:
        dirs = [collect(args.env_id, args.num_success, args.out, observations, start_noise=args.start_noise)]
    print(summary_table([validate_task(d) for d in dirs]))


def _collect_dagger(args: CollectDagger) -> None:
    from physmani_ms.data.dagger import collect_dagger
    from physmani_ms.data.dataset import summary_table, validate_task

    task_dir = collect_dagger(args.env_id, args.policy, args.data, args.out, args.handover, args.episodes,
                              None if args.observations == "none" else args.observations)
    print(summary_table([validate_task(task_dir)]))


def _dataset_info(args: DatasetInfo) -> None:
    from physmani_ms.data.dataset import fix_task, summary_table, task_dirs, validate_task

    dirs = task_dirs(args.root)
    for task_dir in dirs if args.fix else ():
        for fixed in fix_task(task_dir):
            print(f"fixed: {fixed}")
    print(summary_table([validate_task(d) for d in dirs]))


def _build_native(args: BuildNative) -> None:
    from physmani_ms.world_model.native_rasterizer import build

    print(f"native CPU rasteriser ready: {build(verbose=args.verbose).__file__}")


COMMANDS = {"tasks": (Tasks, _tasks), "demo": (Demo, _demo), "wm-eval": (WmEval, _wm_eval),
            "expert": (Expert, _expert), "eval": (Eval, _eval), "eval-merge": (EvalMerge, _eval_merge),
            "eval-checkpoints": (EvalCheckpoints, _eval_checkpoints), "eval-compare": (EvalCompare, _eval_compare),
            "video-strip": (VideoStrip, _video_strip),
            "train": (Train, _train), "wm-features": (WmFeatures, _wm_features), "collect": (Collect, _collect),
            "collect-dagger": (CollectDagger, _collect_dagger),
            "dataset-info": (DatasetInfo, _dataset_info), "build-native": (BuildNative, _build_native)}


def main(argv: list[str] | None = None) -> int:
    args = tyro.extras.subcommand_cli_from_dict(
        {name: cls for name, (cls, _) in COMMANDS.items()}, args=argv, prog="physmani-ms"
    )
    run = next(fn for cls, fn in COMMANDS.values() if isinstance(args, cls))
    from physmani_ms.world_model.native_rasterizer import NativeBuildError

    try:
        run(args)
    except ValueError as err:
        print(f"physmani-ms: error: {err}", file=sys.stderr)
        return 2
    except NativeBuildError as err:
        print(f"physmani-ms: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
