"""``physmani-ms wm-eval``: the harness against a closed-form motion, and the CLI end to end on
a real PhysMani stream (JSON shape of the issue, Markdown from that JSON, figures, resume)."""

import json

import pytest
from PIL import Image

from physmani_ms.cli import main
from physmani_ms.world_model import evaluation
from physmani_ms.world_model.evaluation import EvalSettings, evaluate_stream
from physmani_ms.world_model.streams import Stream
from synthetic_scene import TARGET_ID, RigidScene


def test_const_vel_recovers_a_constant_velocity_through_the_harness():
    """The block moves 3 cm per frame; the harness' observed centres (segmented pixels back-
    projected) extrapolated at their finite-difference velocity must land within 5 mm at +5
    (15 cm away), which checks the stream's timing and the centre measurement together."""
    scene = RigidScene(velocity=(0.6, 0.0, 0.0), size=64)
    stream = Stream("synthetic", 0, 0.05, TARGET_ID, [scene.frame(k * 0.05) for k in range(8)])
    result = evaluate_stream(stream, EvalSettings("synthetic", horizon=5, frames=8, methods=("const_vel",)))
    h5 = result.samples["const_vel"]["5"]["traj_err"]
    assert len(h5) == 2  # k = 1, 2 have a frame 5 steps later
    assert max(h5) < 0.005


@pytest.fixture(scope="module")
def wm_eval_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("wm_eval") / "run.json"
    argv = ["wm-eval", "--env-id", "PhysManiPickCube-v1", "--episodes", "1", "--frames", "7", "--horizon", "5",
            "--json", str(out)]
    assert main(argv) == 0
    return argv, out


def test_wm_eval_writes_the_issue_json_and_its_table(wm_eval_run):
    _, out = wm_eval_run
    summary = json.loads(out.read_text())
    methods = summary["methods"]
    assert set(methods) == {"ours", "static", "const_vel", "freegave_online"}
    for name in ("ours", "freegave_online"):
        assert set(methods[name]) == {"h1", "h5", "ms_per_update"}
        assert set(methods[name]["h1"]) == {"psnr", "ssim", "logrmse", "target_psnr", "traj_err"}
        assert methods[name]["ms_per_update"] > 0
        assert 5 < methods[name]["h1"]["psnr"] < 60 and 0 < methods[name]["h1"]["ssim"] <= 1
    assert set(methods["static"]) == {"h1", "h5"}  # no fitting of its own, so no time
    assert set(methods["const_vel"]["h1"]) == {"traj_err"}  # a centre only
    assert summary["lpips"].startswith("skipped")
    # 5 updates (frames 1..5), each forecasting as far as frame 6 allows.
    assert len(summary["psnr_over_time"]["ours"]) == 5
    table = out.with_suffix(".md").read_text()
    assert f"| ours | +1 (50 ms) | {methods['ours']['h1']['psnr']:.2f} |" in table
    for png in ("psnr_over_time.png", "future_frames.png", "velocity.png"):
        with Image.open(out.parent / png) as img:
            assert img.size[0] > 200 and img.size[1] > 150


def test_wm_eval_resumes_from_finished_episodes(wm_eval_run, monkeypatch):
    argv, out = wm_eval_run
    before = json.loads(out.read_text())

    def no_recording(*args, **kwargs):
        raise AssertionError("a finished episode was streamed again")

    monkeypatch.setattr(evaluation, "record_stream", no_recording)
    assert main(argv) == 0
    assert json.loads(out.read_text()) == before


def test_wm_eval_bad_method_is_one_line(capsys, tmp_path):
    assert main(["wm-eval", "--methods", "ours", "oracle", "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["physmani-ms: error: unknown method 'oracle'; allowed: ours, static, const_vel, freegave_online"]


def test_wm_eval_bad_lpips_file_fails_before_any_streaming(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluation, "record_stream", lambda *a, **k: pytest.fail("streamed before checking the file"))
    bad = tmp_path / "weights.pth"
    bad.write_bytes(b"not a torch file")
    assert main(["wm-eval", "--lpips-weights", str(bad), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "LPIPS weights file" in err[0] and "weights.pth" in err[0]
