"""matplotlib figures written as PNG: pyplot on the file-only Agg backend, imported when a figure
is drawn, and an atomic save."""

from __future__ import annotations

from pathlib import Path

from physmani_ms.atomic_io import atomic_path


def pyplot():
    """matplotlib's pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path) -> None:
    """``fig`` as a PNG at ``path`` (atomically), then closed."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
