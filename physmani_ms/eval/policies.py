"""The policies the evaluation harness runs, behind two interfaces.

- :class:`TimedPolicy`: queried by the harness's closed loop (``closed_loop.py``) for a timed
  action (``physmani_ms/actions.py``: its step, frame and unit conventions) for each env it names; the loop
  executes it on time. ``query(task, obs, env_ids, step, proprio)`` gets the batched
  observation (``obs_mode`` of the policy, leading env dimension), the step of the query and
  each asking env's proprioception history, and returns one :class:`TimedAction` per env id, in
  order, of the protocol (``chunk`` or ``keypose``) and chunk length (``horizon``) it was made
  with. Policies here: ``random`` (the lower bound), ``expert-trajectory`` (the expert's own
  commanded TCP targets of the same seed, the chunk protocol's ceiling), ``expert-keyposes``
  (its keyposes with their steps, the keypose protocol's ceiling) and a trained checkpoint
  (``physmani-ms train``'s ``.pt``, on point-cloud observations). A policy with
  ``observes_every_step`` also gets ``observe(task, obs, step)`` at reset (step 0) and after
  every step, before any query there: the ``world_model`` dynamics source runs the world model
  on every frame.
- :class:`StepPolicy`: acts at every step itself, with its own tracking. The only one is
  ``expert``, the privileged scripted expert (the upper bound), which needs one env
  (``num_envs == 1``) and reads the true state.

The expert ceilings run the expert first, on the same seed in a fresh CPU env
(:func:`record_expert`). A fixture's motion depends only on sim time and the seed, so a loop
that executes on time replays the expert's interaction; what it loses is the executor's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from physmani_ms.data.instructions import instruction_for
from physmani_ms.actions import ACTIONS, DEFAULT_HORIZON, TimedAction
from physmani_ms.experts import Keypose, expert_for
from physmani_ms.experts.base import down_pose
from physmani_ms.tasks.envs import make_task_env
from physmani_ms.policy.dynamics import WorldModelDynamics
from physmani_ms.world_model.gaussians import RGBDFrame

POLICY_NAMES = ("expert", "expert-trajectory", "expert-keyposes", "random")
NOISES = ("fixed", "fresh")
"""A checkpoint's head noise per query (:class:`CheckpointPolicy`)."""

RANDOM_WORKSPACE = ((-0.3, 0.25), (-0.3, 0.3), (0.02, 0.35))
"""m, world x, y, z ranges of the random policy's keyposes: the table area the tasks use, in
front of the robot (its base is at x = -0.615)."""


class TimedPolicy:
    """Base of the closed-loop policies: :meth:`reset` at each episode start, then :meth:`query`.
    ``action`` is the protocol it answers in and ``horizon`` the chunk length J."""

    name = ""
    obs_mode = "state"
    observes_every_step = False

    def __init__(self, action: str = "chunk", horizon: int = DEFAULT_HORIZON):
        self.action, self.horizon = action, horizon

    def reset(self, seeds: list[int], env_id: str) -> None:
        """A new episode in each env, with these seeds (one per env)."""

    def observe(self, task, obs: dict, step: int) -> None:
        """The observation after ``step`` env steps (0: the reset), if ``observes_every_step``."""

    def record_extras(self, env: int) -> dict:
        """Fields this policy adds to env ``env``'s episode record (none by default)."""
        return {}

    def query(self, task, obs: dict, env_ids: list[int], step: int, proprio: np.ndarray) -> list[TimedAction]:
        """Timed actions for ``env_ids``, queried at ``step``; ``proprio`` [len(env_ids), 3, 8]
        is each one's TCP pose and finger opening (m) at steps t - 2q, t - q and t (clamped at 0;
        q the query spacing), oldest first, as the dataset's samples have it."""
        raise NotImplementedError


class StepPolicy:
    """A policy that runs a whole episode itself, acting at every step (one env)."""

    name = ""

    def run(self, env) -> tuple[bool, int, str]:
        """From the freshly reset ``env``: ``(success, steps, failure reason or "")``."""
        raise NotImplementedError


class ExpertPolicy(StepPolicy):
    """The task's privileged scripted expert (``physmani_ms.experts``), acting as it does in
    ``physmani-ms expert``."""

    name = "expert"

    def __init__(self, env_id: str):
        self.expert_cls = expert_for(env_id)

    def run(self, env) -> tuple[bool, int, str]:
        outcome = self.expert_cls(env).run()
        return outcome.success, outcome.steps, outcome.failure


class RandomPolicy(TimedPolicy):
    """One pose per query drawn uniformly in :data:`RANDOM_WORKSPACE`, pointing down at a
    uniform yaw, the gripper open or closed with probability 1/2; a keypose due ``horizon``
    steps later, or a chunk holding that pose. Each env's draws depend only on its seed."""

    name = "random"

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.rngs = [np.random.default_rng(seed) for seed in seeds]

    def query(self, task, obs, env_ids, step, proprio) -> list[TimedAction]:
        actions = []
        for i in env_ids:
            rng = self.rngs[i]
            p = [rng.uniform(*RANDOM_WORKSPACE[axis]) for axis in range(3)]
            pose = down_pose(p, yaw=rng.uniform(-math.pi / 2, math.pi / 2))
            pose, gripper_open = np.concatenate([pose.p, pose.q]), bool(rng.random() < 0.5)
            if self.action == "keypose":
                actions.append(TimedAction.keypose(pose, gripper_open, self.horizon))
            else:
                actions.append(TimedAction.chunk(np.tile(pose, (self.horizon, 1)), [gripper_open] * self.horizon))
        return actions


@dataclass
class ExpertRecording:
    """What the expert did on one seed: its keyposes, and at every step s its commanded TCP
    target ``waypoints[s - 1]`` [7] (forward kinematics of its ``pd_joint_pos`` target) and
    gripper command ``gripper_open[s - 1]``."""

    keyposes: list[Keypose]
    success: bool
    steps: int
    waypoints: np.ndarray  # [steps, 7]
    gripper_open: np.ndarray  # [steps] bool


def record_expert(env_id: str, seed: int) -> ExpertRecording:
    """Run the expert of ``env_id`` on ``seed`` in a fresh CPU env and keep what it commanded."""
    env = make_task_env(env_id)
    try:
        env.reset(seed=seed)
        expert = expert_for(env_id)(env)
        outcome = expert.run()
        waypoints = expert.arm.tcp_poses(outcome.actions[:, :7])
    finally:
        env.close()
    return ExpertRecording(outcome.keyposes, outcome.success, outcome.steps, waypoints, outcome.actions[:, 7] > 0)


class ExpertTrajectoryPolicy(TimedPolicy):
    """The expert's commanded TCP targets: at a query at step t, those of steps t + 1 ... t + J
    of the expert's recording on the same seed (fewer near its end; the arm then holds). The
    chunk protocol's ceiling."""

    name = "expert-trajectory"

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.recordings = [record_expert(env_id, seed) for seed in seeds]

    def record_extras(self, env: int) -> dict:
        """The expert's own outcome on the seed, for a paired comparison."""
        return dict(expert_success=self.recordings[env].success, expert_steps=self.recordings[env].steps)

    def query(self, task, obs, env_ids, step, proprio) -> list[TimedAction]:
        actions = []
        for i in env_ids:
            rec = self.recordings[i]
            rows = slice(step, min(step + self.horizon, len(rec.waypoints)))
            offsets = np.arange(rows.start, rows.stop) - step + 1
            actions.append(TimedAction(offsets, rec.waypoints[rows], rec.gripper_open[rows]))
        return actions


class ExpertKeyposePolicy(ExpertTrajectoryPolicy):
    """The expert's keyposes with their steps: at a query at step t, the first keypose the
    expert recorded after step t on the same seed, due at its recorded step (none once past the
    last: the arm holds). The keypose protocol's ceiling."""

    name = "expert-keyposes"

    def query(self, task, obs, env_ids, step, proprio) -> list[TimedAction]:
        actions = []
        for i in env_ids:
            ahead = next((k for k in self.recordings[i].keyposes if k.step > step), None)
            actions.append(TimedAction() if ahead is None else
                           TimedAction.keypose(ahead.tcp_pose, ahead.gripper_open, ahead.step - step))
        return actions


class CheckpointPolicy(TimedPolicy):
    """A trained policy (``physmani-ms train``'s checkpoint): point-cloud observations, the
    episode's instruction (``data/instructions.py``, by seed) and the loop's proprioception
    history (steps t - 2q, t - q, t), as in training; with the checkpoint's ``oracle`` dynamics,
    the live simulator's velocities; with ``world_model``, one online world model per env, fitted
    on the reset frame and updated on every step's frame (its update time is not charged as
    latency: it runs between queries, as PhysMani's does). It answers in the protocol it was
    trained for: a chunk of its J waypoints at offsets 1 ... J, or the next keypose at its
    predicted offset. ``noise="fixed"`` (the default) draws each env's head noise from a
    generator seeded with its episode seed at every query, so that a query is deterministic and
    the policy does not jump between modes from one query to the next; ``"fresh"`` draws new
    noise at each query from one generator per episode batch. ``last_context``: the model's
    :meth:`~physmani_ms.policy.model.ActionPolicy.context` at the latest query (its located
    bodies and phase logit, one row per queried env), for tracing."""

    obs_mode = "pointcloud"

    def __init__(self, path: str, env_id: str, action: str = "chunk", horizon: int = DEFAULT_HORIZON,
                 world_model: Callable | None = None, query_every: int = 10, noise: str = "fixed"):
        from physmani_ms.policy.checkpoint import load_checkpoint, load_policy

        state = load_checkpoint(path)
        if env_id not in state["tasks"]:
            raise ValueError(f"checkpoint {path!r} was trained on {', '.join(state['tasks'])}, not {env_id!r}")
        if noise not in NOISES:
            raise ValueError(f"invalid noise {noise!r}; allowed: {', '.join(NOISES)}")
        super().__init__(action, horizon)
        self.name, self.model, self.noise = path, load_policy(state), noise
        self.last_context: dict | None = None
        config = self.model.config
        trained = dict(action=config.action, query_every=config.query_every,
                       **(dict(horizon=config.horizon) if config.action == "chunk" else {}))
        asked = dict(action=action, query_every=query_every, horizon=horizon)
        for key, value in trained.items():
            if asked[key] != value:
                raise ValueError(f"checkpoint {path!r} was trained with {key} {value!r}, not {asked[key]!r}; "
                                 f"allowed: --{key.replace('_', '-')} {value}")
        self.observes_every_step = config.dynamics == "world_model"
        if world_model is not None and not self.observes_every_step:
            raise ValueError(f"--world-model-preset and --world-model-set apply to a world_model checkpoint; {path!r} has "
                             f"dynamics {config.dynamics!r}")
        saved = config.world_model
        self.world_model = saved if world_model is None else world_model(saved)

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.seeds = seeds
        self.instructions = [instruction_for(env_id, seed) for seed in seeds]
        self.generator = torch.Generator().manual_seed(seeds[0])  # fresh noise: one stream per episode batch
        self.world_models = ([WorldModelDynamics(self.world_model) for _ in seeds]
                             if self.observes_every_step else [])

    def observe(self, task, obs: dict, step: int) -> None:
        for i, dynamics in enumerate(self.world_models):
            dynamics.observe(RGBDFrame.from_maniskill_pointcloud(obs, i), step, task, i)

    def query(self, task, obs, env_ids, step, proprio) -> list[TimedAction]:
        from physmani_ms.policy.features import oracle_dynamics
        from physmani_ms.policy.observation import from_pointcloud_obs

        full = from_pointcloud_obs(obs)
        if self.model.config.dynamics == "oracle":
            full = oracle_dynamics(task, full, self.model.config.dynamics_points, self.seeds, step)
        elif self.model.config.dynamics == "world_model":
            features = [dynamics.features() for dynamics in self.world_models]
            full.gaussians = torch.stack([g for g, _ in features]).to(full.xyz.device)
            full.components = torch.stack([c for _, c in features]).to(full.xyz.device)
        picked = full.select(env_ids)
        picked.proprio = torch.as_tensor(proprio, dtype=torch.float32, device=picked.xyz.device)
        device = next(self.model.parameters()).device
        generator = ([torch.Generator().manual_seed(int(self.seeds[i])) for i in env_ids] if self.noise == "fixed"
                     else self.generator)
        waypoints, offsets, self.last_context = self.model.select_action_with_context(
            picked.to(device), [self.instructions[i] for i in env_ids], generator)
        waypoints, offsets = waypoints.cpu().numpy().astype(np.float64), offsets.cpu().numpy()
        return [TimedAction(k, w[:, :7], w[:, 7] > 0.5) for w, k in zip(waypoints, offsets)]


def make_policy(name: str, env_id: str, action: str = "chunk", horizon: int = DEFAULT_HORIZON,
                world_model: Callable | None = None, query_every: int = 10,
                noise: str = "fixed") -> TimedPolicy | StepPolicy:
    """The policy called ``name`` (one of :data:`POLICY_NAMES`, or a checkpoint file) for
    ``env_id``, answering in protocol ``action`` (:data:`~physmani_ms.actions.ACTIONS`)
    with chunks of ``horizon`` waypoints. ``world_model`` (a world_model checkpoint only) maps
    the checkpoint's saved world-model config to the one the loop runs (``EvalSettings.world_model``);
    a checkpoint must be run with the ``action``, ``horizon`` and ``query_every`` it was trained
    with, and takes ``noise`` (:data:`NOISES`)."""
    if action not in ACTIONS:
        raise ValueError(f"invalid action {action!r}; allowed: {', '.join(ACTIONS)}")
    if world_model is not None and not name.endswith(".pt"):
        raise ValueError(f"--world-model-preset and --world-model-set apply to a world_model checkpoint, not policy {name!r}")
    if name == "expert":
        return ExpertPolicy(env_id)
    if name.endswith(".pt"):
        return CheckpointPolicy(name, env_id, action, horizon, world_model, query_every, noise)
    policies = {"random": RandomPolicy, "expert-trajectory": ExpertTrajectoryPolicy,
                "expert-keyposes": ExpertKeyposePolicy}
    if name not in policies:
        raise ValueError(f"unknown policy {name!r}; allowed: {', '.join(POLICY_NAMES)} or a checkpoint file (.pt)")
    if name == "expert-trajectory" and action != "chunk":
        raise ValueError("policy 'expert-trajectory' answers in chunks, not action 'keypose'; allowed: --action chunk")
    if name == "expert-keyposes" and action != "keypose":
        raise ValueError("policy 'expert-keyposes' answers in keyposes, not action 'chunk'; allowed: --action keypose")
    return policies[name](action, horizon)
