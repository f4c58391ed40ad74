"""Where a DAgger collection's policy left the arm: the TCP's distance to the body to grasp at
each episode's handover step, against the base demos at the same steps.

    .venv/bin/python benchmarks/dagger_handover.py --dagger outputs/dagger_augment_long \
        [--data outputs/demos] [--env-id PhysManiPickCube-v1]

Reads only the recorded files: the TCP from ``timed/proprio`` (world frame, m) and the body's
position from ``env_states/actors/<body>`` (the first body of ``data.bodies.BODIES``). Prints
the handover steps (min / median / max), the DAgger distances (median, 90th percentile), the
median over the demos of their distance at each handover step (median over episodes), the
episode lengths (median, steps) and the sample counts of the two train splits.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np

from physmani_ms.data.bodies import BODIES, task_name
from physmani_ms.data.dataset import DemoDataset
from physmani_ms.data.timed_labels import HANDOVER


def episodes(path: Path, body: str) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(handover step or 0, TCP positions [T + 1, 3], body positions [T + 1, 3]) per episode."""
    with h5py.File(path, "r") as f:
        return [(int(f[k].attrs.get(HANDOVER, 0)), f[k]["timed/proprio"][:, :3], f[k][f"env_states/actors/{body}"][:, :3])
                for k in f]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dagger", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=Path("outputs/demos"))
    parser.add_argument("--env-id", default="PhysManiPickCube-v1")
    args = parser.parse_args()
    body = BODIES[task_name(args.env_id)][0]
    dagger = episodes(args.dagger / args.env_id / "trajectory.h5", body)
    demos = episodes(args.data / args.env_id / "trajectory.h5", body)
    at = lambda tcp, pos, t: float(np.linalg.norm(tcp[min(t, len(tcp) - 1)] - pos[min(t, len(pos) - 1)]))  # noqa: E731
    handovers = [h for h, _, _ in dagger]
    distances = [at(tcp, pos, h) for h, tcp, pos in dagger]
    demo_distances = [np.median([at(tcp, pos, h) for _, tcp, pos in demos]) for h in handovers]
    count = lambda root: len(DemoDataset(root, "train", [args.env_id], "chunk", horizon=16))  # noqa: E731
    print(f"{len(dagger)} DAgger episodes; handover step min / median / max: "
          f"{min(handovers)} / {np.median(handovers):.0f} / {max(handovers)}")
    print(f"TCP to the {body} at the handover: median {100 * np.median(distances):.1f} cm, "
          f"90th percentile {100 * np.percentile(distances, 90):.1f} cm")
    print(f"the demos at the same steps: median {100 * np.median(demo_distances):.1f} cm")
    print(f"episode length, median: DAgger {np.median([len(t) - 1 for _, t, _ in dagger]):.0f} steps, "
          f"demos {np.median([len(t) - 1 for _, t, _ in demos]):.0f}")
    print(f"train samples (chunk): DAgger {count(args.dagger)}, demos {count(args.data)}")


if __name__ == "__main__":
    main()
