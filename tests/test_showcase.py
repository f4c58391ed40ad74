"""`physmani-ms demo` writes a contact sheet and ManiSkill-recorded MP4s with the right frames."""

import imageio.v3 as iio
import numpy as np
from PIL import Image

from physmani_ms.cli import main


def test_demo_writes_sheet_frames_and_videos(tmp_path):
    ids = ["PhysManiPushButton-v1", "PhysManiPushButtonHigh-v1"]
    assert main(["demo", "--out", str(tmp_path), "--env-ids", *ids, "--size", "96",
                 "--video-seconds", "1.5"]) == 0
    sheet = np.asarray(Image.open(tmp_path / "contact_sheet.png"))
    assert sheet.shape == (96, 4 * 96, 3)  # one row: two tasks x (reset, +1 s)
    for env_id in ids:
        pair = np.asarray(Image.open(tmp_path / "frames" / f"{env_id}.png")).astype(int)
        reset, later = pair[:, :96], pair[:, 96:]
        assert np.abs(reset[16:] - later[16:]).mean() > 0.5  # the button box moved (labels excluded)
        frames = iio.imread(tmp_path / "videos" / f"{env_id}.mp4")
        assert frames.shape[0] == 1 + 30  # reset frame + 1.5 s at 20 Hz
        assert frames.shape[1:3] == (96, 96)
    assert not list(tmp_path.rglob("*.tmp*")) and not [p for p in tmp_path.iterdir() if p.name.startswith("tmp")]
