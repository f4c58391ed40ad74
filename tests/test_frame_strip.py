"""Frame strips of episode videos (``physmani-ms video-strip``): an MP4 written here whose frame i
is a flat grey of level 8 i, read back at the evenly spaced indices worked out by hand."""

import imageio.v3 as iio
import numpy as np
import pytest

from physmani_ms.cli import main
from physmani_ms.eval.frame_strip import pick_frames


def grey_video(path, count: int) -> None:
    frames = np.stack([np.full((64, 96, 3), 8 * i, dtype=np.uint8) for i in range(count)])
    iio.imwrite(path, frames, plugin="FFMPEG", fps=20)


def test_frames_are_evenly_spaced_from_first_to_last(tmp_path):
    grey_video(tmp_path / "ep.mp4", 29)
    images, indices = pick_frames(tmp_path / "ep.mp4", 8)
    assert indices == [0, 4, 8, 12, 16, 20, 24, 28]  # 28 / 7 = 4 apart
    for image, index in zip(images, indices):
        assert image.shape == (64, 96, 3)
        assert np.median(image) == pytest.approx(8 * index, abs=3)  # the codec's rounding


def test_strip_png_shows_the_first_and_last_frames(tmp_path, capsys):
    grey_video(tmp_path / "a.mp4", 25)
    grey_video(tmp_path / "b.mp4", 13)
    out = tmp_path / "strip.png"
    assert main(["video-strip", str(tmp_path / "a.mp4"), str(tmp_path / "b.mp4"), "--out", str(out),
                 "--frames", "3", "--labels", "success", "failure"]) == 0
    strip = iio.imread(out)[..., :3].astype(int)
    levels = set(np.unique(strip.reshape(-1, 3)[:, 0]))
    for level in (0, 96, 192, 48):  # a: frames 0, 12, 24; b: 0, 6, 12
        assert any(abs(level - seen) <= 3 for seen in levels)


@pytest.mark.parametrize("argv, needle", [
    (["missing.mp4"], "video 'missing.mp4' does not exist"),
    (["--frames", "1", "missing.mp4"], "frames=1; a strip needs at least 2"),
])
def test_bad_strip_input_is_one_line(argv, needle, tmp_path, capsys):
    assert main(["video-strip", *argv, "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err
