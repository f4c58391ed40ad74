"""The settings of an evaluation run (``physmani-ms eval``'s options; see ``harness.py``)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from physmani_ms.actions import DEFAULT_HORIZON

RESULT_SETTINGS = ("policy", "action", "horizon", "latency", "query_every", "noise", "speed_scale", "variant",
                   "world_model_preset", "world_model_set")
"""The settings an episode's result depends on: a resumed run must have the same ones."""


@dataclass(frozen=True)
class EvalSettings:
    env_ids: tuple[str, ...] = ("PhysManiPickCube-v1",)
    seeds: str = "0-9"
    """Seeds: 'A-B' (inclusive), 'A,B,C' or a mix."""
    policy: str = "expert"
    """expert (the scripted expert, acting per step), expert-trajectory (its commanded TCP
    targets of the same seed, as chunks), expert-keyposes (its keyposes with their steps),
    random, or a checkpoint (.pt)."""
    action: str = "chunk"
    """The timed action protocol: chunk (J waypoints, one per step, tracked by IK) or keypose
    (the next keypose and its step, planned to arrive then)."""
    horizon: int = DEFAULT_HORIZON
    """J, the waypoints of a chunk (16 = 800 ms); at least query_every + the latency's steps."""
    latency: str = "0"
    """Milliseconds charged per policy query in sim time (ceil(L / 50) steps), or 'measured'."""
    query_every: int = 10
    """Steps between policy queries (keypose: also at each arrival)."""
    noise: str = "fixed"
    """A checkpoint's head noise: fixed (seeded by the episode's seed at every query) or fresh
    (new at each query)."""
    speed_scale: float | None = None
    """Override every task's fixture speed scale."""
    variant: str | None = None
    """Drop Hoop's generalisation sets: color, shape or motion (Drop Hoop ids only)."""
    workers: int = 1
    """CPU worker processes, one env each."""
    num_envs: int = 1
    """Envs in one GPU-sim env (needs CUDA)."""
    shard: str = "0/1"
    """'i/n': evaluate every n-th (task, seed) from the i-th; join shards with eval-merge."""
    video: bool = False
    """Save an MP4 per episode (ManiSkill's RecordEpisode) beside the JSON."""
    world_model_preset: str | None = None
    """A world_model checkpoint: run this world-model preset in the loop instead of the config
    saved in the checkpoint (small or paper; default: the checkpoint's)."""
    world_model_set: tuple[str, ...] = ()
    """A world_model checkpoint: settings over its world-model config (or over --world-model-preset),
    KEY=VALUE by dotted path with JSON values, e.g. known_poses=true."""

    def world_model(self, saved):
        """The world-model config the loop runs, given the checkpoint's ``saved`` one."""
        from physmani_ms.world_model.config import world_model_from_flags

        return world_model_from_flags(self.world_model_preset, self.world_model_set, saved)

    def result_settings(self) -> dict:
        """The :data:`RESULT_SETTINGS` as JSON values (tuples as lists), as a run's settings.json holds them."""
        return json.loads(json.dumps({k: v for k, v in asdict(self).items() if k in RESULT_SETTINGS}))
