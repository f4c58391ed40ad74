"""Policy latency, charged in simulated time: a new keypose arrives ``steps`` control steps
after the query, and the arm keeps executing its previous target meanwhile.

``Latency.parse("250")`` charges a fixed 250 ms: ceil(250 / 50) = 5 steps at the tasks' 20 Hz.
``Latency.parse("measured")`` charges the measured wall time of the query (the world-model
update and the policy's inference), so the result depends on the host; both are recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Latency:
    ms: float | None  # None: measured

    @classmethod
    def parse(cls, spec: str) -> Latency:
        """``"measured"`` or a non-negative number of milliseconds (``"0"``, ``"250"``)."""
        if spec == "measured":
            return cls(None)
        try:
            ms = float(spec)
        except ValueError:
            ms = -1.0
        if not (math.isfinite(ms) and ms >= 0):
            raise ValueError(f"invalid latency {spec!r}; allowed: milliseconds >= 0 (e.g. 0, 100, 250) or 'measured'")
        return cls(ms)

    def steps(self, wall_s: float, control_timestep: float) -> int:
        """Control steps to charge for a query that took ``wall_s`` seconds of wall time."""
        ms = 1000 * wall_s if self.ms is None else self.ms
        return math.ceil(ms / (1000 * control_timestep) - 1e-9)

    def __str__(self) -> str:
        return "measured" if self.ms is None else f"{self.ms:g}"
