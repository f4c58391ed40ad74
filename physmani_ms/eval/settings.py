"""The settings of an evaluation run (``physmani-ms eval``'s options; see ``harness.py``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

RESULT_SETTINGS = ("policy", "latency", "query_every", "speed_scale", "variant")
"""The settings an episode's result depends on: a resumed run must have the same ones."""


@dataclass(frozen=True)
class EvalSettings:
    env_ids: tuple[str, ...] = ("PhysManiPickCube-v1",)
    seeds: str = "0-9"
    """Seeds: 'A-B' (inclusive), 'A,B,C' or a mix."""
    policy: str = "expert"
    """expert (the scripted expert, acting per step), expert-keyposes (its keyposes through the
    planner) or random (random keyposes)."""
    latency: str = "0"
    """Milliseconds charged per policy query in sim time (ceil(L / 50) steps), or 'measured'."""
    query_every: int = 10
    """Steps between policy queries (sooner when the keypose is reached)."""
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

    def result_settings(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k in RESULT_SETTINGS}
