"""Frame strips of episode videos: for each MP4 (``eval --video``'s ``<stem>_videos/*.mp4``), one
row of ``frames`` frames evenly spaced over the episode, first and last included, with the row's
label above it; written as one PNG.

Frames are read with imageio's ffmpeg plugin, RGB uint8 [H, W, 3].
"""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np

from physmani_ms.figures import pyplot, save_png


def pick_frames(video: Path, frames: int) -> tuple[list[np.ndarray], list[int]]:
    """``frames`` frames of ``video`` at evenly spaced indices from the first to the last, and
    those indices. A one-line ValueError for a missing or unreadable file."""
    if frames < 2:
        raise ValueError(f"frames={frames}; a strip needs at least 2 (the first and the last)")
    if not Path(video).is_file():
        raise ValueError(f"video {str(video)!r} does not exist")
    try:
        clip = iio.imread(video, plugin="FFMPEG")
    except (OSError, RuntimeError) as err:
        raise ValueError(f"video {str(video)!r} cannot be read ({type(err).__name__})") from None
    indices = np.linspace(0, len(clip) - 1, frames).round().astype(int).tolist()
    return [clip[i] for i in indices], indices


def frame_strip(videos: list[Path], path: Path, frames: int = 8, labels: list[str] | None = None) -> Path:
    """One row per video of ``frames`` frames (:func:`pick_frames`), titled by ``labels`` (default:
    the file names), as a PNG at ``path`` (atomically); returns ``path``."""
    labels = labels or [Path(v).stem for v in videos]
    if len(labels) != len(videos):
        raise ValueError(f"{len(labels)} labels for {len(videos)} videos; give one per video")
    plt = pyplot()
    fig, axes = plt.subplots(len(videos), frames, figsize=(1.6 * frames, 1.5 * len(videos)), squeeze=False)
    for row, (video, label) in enumerate(zip(videos, labels)):
        images, indices = pick_frames(video, frames)
        for col, (image, index) in enumerate(zip(images, indices)):
            ax = axes[row, col]
            ax.imshow(image)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlabel(f"frame {index}", fontsize=7)
        axes[row, 0].set_title(label, fontsize=8, loc="left")
    fig.tight_layout()
    save_png(fig, Path(path))
    return Path(path)
