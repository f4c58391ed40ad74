"""The policies the evaluation harness runs, behind two interfaces.

- :class:`KeyposePolicy`: queried by the harness's closed loop (``closed_loop.py``) for the next
  keypose of each env it names; the harness plans to it and executes it. ``query(task, obs,
  env_ids)`` gets the batched observation (``obs_mode`` of the policy, leading env dimension)
  and returns one :class:`KeyposeCommand` per env id, in order. Policies here: ``random``
  (the lower bound), ``expert-keyposes`` (the expert's own keyposes of the same seed, the
  keypose path's upper bound) and a trained checkpoint (``physmani-ms train``'s ``.pt``, on
  point-cloud observations). A policy with ``observes_every_step`` also gets
  ``observe(task, obs, step)`` at reset (step 0) and after every step, before any query there:
  the ``world_model`` dynamics source runs the world model on every frame.
- :class:`StepPolicy`: acts at every step itself, with its own tracking. The only one is
  ``expert``, the privileged scripted expert (the upper bound), which needs one env
  (``num_envs == 1``) and reads the true state.

Conventions: poses are world-frame TCP poses ``[7]`` (p xyz in m, q wxyz); ``gripper_open`` is
the gripper command once the pose is reached, True open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from physmani_ms.data.instructions import instruction_for
from physmani_ms.experts import Keypose, expert_for
from physmani_ms.experts.base import down_pose
from physmani_ms.experts.planning import angle_between
from physmani_ms.experts.runner import make_expert_env
from physmani_ms.policy.dynamics import WorldModelDynamics
from physmani_ms.world_model.gaussians import RGBDFrame

POLICY_NAMES = ("expert", "expert-keyposes", "random")

RANDOM_WORKSPACE = ((-0.3, 0.25), (-0.3, 0.3), (0.02, 0.35))
"""m, world x, y, z ranges of the random policy's keyposes: the table area the tasks use, in
front of the robot (its base is at x = -0.615)."""

REACHED_POSITION = 0.015  # m, TCP to keypose, for expert-keyposes to move on to the next one
REACHED_ANGLE = 0.15  # rad


@dataclass
class KeyposeCommand:
    """The next keypose of one env: TCP pose [7] (world p xyz + q wxyz), the gripper command
    once there (True open); ``pose=None`` holds the arm where it is."""

    pose: np.ndarray | None
    gripper_open: bool


class KeyposePolicy:
    """Base of the keypose policies: :meth:`reset` at each episode start, then :meth:`query`."""

    name = ""
    obs_mode = "state"
    observes_every_step = False

    def reset(self, seeds: list[int], env_id: str) -> None:
        """A new episode in each env, with these seeds (one per env)."""

    def observe(self, task, obs: dict, step: int) -> None:
        """The observation after ``step`` env steps (0: the reset), if ``observes_every_step``."""

    def query(self, task, obs: dict, env_ids: list[int]) -> list[KeyposeCommand]:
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


class RandomPolicy(KeyposePolicy):
    """Keyposes drawn uniformly in :data:`RANDOM_WORKSPACE`, pointing down at a uniform yaw,
    the gripper open or closed with probability 1/2; each env's draws depend only on its seed."""

    name = "random"

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.rngs = [np.random.default_rng(seed) for seed in seeds]

    def query(self, task, obs: dict, env_ids: list[int]) -> list[KeyposeCommand]:
        commands = []
        for i in env_ids:
            rng = self.rngs[i]
            p = [rng.uniform(*RANDOM_WORKSPACE[axis]) for axis in range(3)]
            pose = down_pose(p, yaw=rng.uniform(-math.pi / 2, math.pi / 2))
            commands.append(KeyposeCommand(np.concatenate([pose.p, pose.q]), bool(rng.random() < 0.5)))
        return commands


class ExpertKeyposePolicy(KeyposePolicy):
    """The expert reduced to keyposes: the keyposes the expert recorded on the same seed (run
    first in a fresh CPU env), given in order; it moves on to the next one once the observed
    TCP is within :data:`REACHED_POSITION` and :data:`REACHED_ANGLE` of the current one. What
    the keypose path loses against the expert's own tracking on moving targets."""

    name = "expert-keyposes"

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.keyposes: list[list[Keypose]] = []
        for seed in seeds:
            env = make_expert_env(env_id)
            try:
                env.reset(seed=seed)
                self.keyposes.append(expert_for(env_id)(env).run().keyposes)
            finally:
                env.close()
        self.index = [0] * len(seeds)

    def query(self, task, obs: dict, env_ids: list[int]) -> list[KeyposeCommand]:
        tcp = task.agent.tcp_pose.raw_pose.cpu().numpy()
        commands = []
        for i in env_ids:
            keyposes = self.keyposes[i]
            if not keyposes:
                commands.append(KeyposeCommand(None, True))
                continue
            current = keyposes[min(self.index[i], len(keyposes) - 1)]
            if self.index[i] < len(keyposes) - 1 and _reached(tcp[i], current.tcp_pose):
                self.index[i] += 1
                current = keyposes[self.index[i]]
            commands.append(KeyposeCommand(np.asarray(current.tcp_pose, dtype=np.float64), current.gripper_open))
        return commands


def _reached(tcp: np.ndarray, pose: np.ndarray) -> bool:
    return (float(np.linalg.norm(tcp[:3] - pose[:3])) < REACHED_POSITION
            and angle_between(tcp[3:].astype(np.float64), pose[3:].astype(np.float64)) < REACHED_ANGLE)


class CheckpointPolicy(KeyposePolicy):
    """A trained keypose policy (``physmani-ms train``'s checkpoint): point-cloud observations,
    the episode's instruction (``data/instructions.py``, by seed) and the TCP at this and the two
    previous queries (the first repeated) as its proprioception history, as in training; with
    the checkpoint's ``oracle`` dynamics, the live simulator's velocities; with ``world_model``,
    one online world model per env, fitted on the reset frame and updated on every step's frame
    (its update time is not charged as latency: it runs between queries, as PhysMani's does)."""

    obs_mode = "pointcloud"
    HISTORY = 3

    def __init__(self, path: str, env_id: str):
        from physmani_ms.policy.train import load_checkpoint, load_policy

        state = load_checkpoint(path)
        if env_id not in state["tasks"]:
            raise ValueError(f"checkpoint {path!r} was trained on {', '.join(state['tasks'])}, not {env_id!r}")
        self.name, self.model = path, load_policy(state)
        self.observes_every_step = self.model.config.dynamics == "world_model"

    def reset(self, seeds: list[int], env_id: str) -> None:
        self.seeds = seeds
        self.instructions = [instruction_for(env_id, seed) for seed in seeds]
        self.history: list[list[torch.Tensor]] = [[] for _ in seeds]
        self.generator = torch.Generator().manual_seed(seeds[0])  # the flow noise: one stream per episode batch
        self.world_models = ([WorldModelDynamics(self.model.config.world_model_preset) for _ in seeds]
                             if self.observes_every_step else [])

    def observe(self, task, obs: dict, step: int) -> None:
        for i, dynamics in enumerate(self.world_models):
            dynamics.observe(RGBDFrame.from_maniskill_pointcloud(obs, i), step)

    def query(self, task, obs: dict, env_ids: list[int]) -> list[KeyposeCommand]:
        from physmani_ms.policy.features import oracle_dynamics
        from physmani_ms.policy.observation import from_pointcloud_obs

        full = from_pointcloud_obs(obs)
        if self.model.config.dynamics == "oracle":
            full = oracle_dynamics(task, full, self.model.config.dynamics_points, self.seeds,
                                   int(task.elapsed_steps.max()))
        elif self.model.config.dynamics == "world_model":
            features = [dynamics.features() for dynamics in self.world_models]
            full.gaussians = torch.stack([g for g, _ in features]).to(full.xyz.device)
            full.components = torch.stack([c for _, c in features]).to(full.xyz.device)
        current = full.proprio[:, -1].cpu()  # [N, 8]
        for i in env_ids:
            self.history[i] = (self.history[i] or [current[i]] * self.HISTORY)[1:] + [current[i]]
        picked = full.select(env_ids)
        picked.proprio = torch.stack([torch.stack(self.history[i]) for i in env_ids]).to(picked.xyz.device)
        device = next(self.model.parameters()).device
        keyposes = self.model.select_action(picked.to(device), [self.instructions[i] for i in env_ids],
                                            self.generator).cpu().numpy()
        return [KeyposeCommand(k[:7].astype(np.float64), bool(k[7] > 0.5)) for k in keyposes]


def make_policy(name: str, env_id: str) -> KeyposePolicy | StepPolicy:
    """The policy called ``name`` (one of :data:`POLICY_NAMES`, or a checkpoint file) for ``env_id``."""
    if name == "expert":
        return ExpertPolicy(env_id)
    if name == "random":
        return RandomPolicy()
    if name == "expert-keyposes":
        return ExpertKeyposePolicy()
    if name.endswith(".pt"):
        return CheckpointPolicy(name, env_id)
    raise ValueError(f"unknown policy {name!r}; allowed: {', '.join(POLICY_NAMES)} or a checkpoint file (.pt)")
