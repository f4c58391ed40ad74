"""``physmani-ms wm-eval``: the harness against closed-form motions (truth from the synthetic
scene's block pose), and the CLI end to end on a real PhysMani expert stream (JSON shape of the
issue, ours' tracking against the simulator's poses, Markdown from that JSON, figures, resume,
bad input)."""

import json

import pytest
import torch
from PIL import Image

from physmani_ms.cli import main
from physmani_ms.world_model_eval import evaluation
from physmani_ms.world_model_eval.evaluation import WorldModelEvalSettings, evaluate_stream
from synthetic_scene import TARGET_ID, RigidScene

TASKS = ["PhysManiPickCube-v1"]


def test_const_vel_recovers_a_constant_velocity_through_the_harness():
    """The block moves 3 cm per frame; its observed centroid (segmented pixels back-projected)
    extrapolated at its finite-difference velocity must land within 5 mm of the true centroid
    of frame 0's block pixels at +5 (15 cm away): the stream's timing, the centre measurement
    and the truth's attachment together."""
    scene = RigidScene(velocity=(0.6, 0.0, 0.0), size=64)
    result = evaluate_stream(scene.stream(8), WorldModelEvalSettings(("synthetic",), horizon=5, frames=8, methods=("const_vel",)))
    h5 = result.samples["const_vel"]["5"]["traj_err"]
    assert len(h5) == 2  # k = 1, 2 have a frame 5 steps later
    assert max(h5) < 0.005


def test_the_harness_truth_turns_frame_0_points_with_the_block():
    """A block turning at 2 rad/s about its vertical axis while translating: the harness' truth
    for frame 0's block pixels at frame k is their closed-form motion, rotated by 2 k dt about
    the block's centre and carried by k dt times the velocity."""
    import math

    scene = RigidScene(velocity=(0.2, 0.1, 0.0), yaw_rate=2.0, size=64)
    truth = evaluation.EpisodeTruth(scene.stream(6), None)
    points = truth.target_points[0]
    attached = truth.attach(points, torch.full((len(points),), TARGET_ID))
    c0 = scene.centre(0.0)
    for k in (1, 5):
        a, t = 2.0 * k * 0.05, k * 0.05
        R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        expected = (points - c0) @ R.T + c0 + scene.velocity * t
        torch.testing.assert_close(attached.at(k), expected, atol=1e-5, rtol=0)


@pytest.fixture(scope="module")
def wm_eval_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("wm_eval") / "run.json"
    argv = ["wm-eval", "--env-ids", *TASKS, "--episodes", "1", "--frames", "7", "--horizon", "5", "--json", str(out)]
    assert main(argv) == 0
    return argv, out


def test_wm_eval_writes_the_issue_json_and_its_table(wm_eval_run):
    _, out = wm_eval_run
    combined = json.loads(out.read_text())
    assert list(combined["tasks"]) == TASKS
    table = out.with_suffix(".md").read_text()
    for env_id, summary in combined["tasks"].items():
        assert summary["stream"] == "expert" and summary["seeds"] == [0]
        methods = summary["methods"]
        assert set(methods) == {"ours", "ours_action", "static", "const_vel", "freegave_online", "ours_field"}
        for name in ("ours", "freegave_online"):
            assert set(methods[name]) == {"h0", "h1", "h5", "ms_per_update", "collapses", "relocations",
                                          "still_drift_max_cm", "still_drift_end_cm", "still_speed_cm_s"}
            assert set(methods[name]["h1"]) == {"psnr", "ssim", "logrmse", "target_psnr", "traj_err", "track_err"}
            assert set(methods[name]["h0"]) == {"traj_err", "track_err", "traj_err_max"}
            assert methods[name]["ms_per_update"] > 0
            assert 5 < methods[name]["h1"]["psnr"] < 60 and 0 < methods[name]["h1"]["ssim"] <= 1
            # A centroid is never farther from the truth's than the points are on average.
            assert methods[name]["h1"]["traj_err"] <= methods[name]["h1"]["track_err"] + 1e-9
        assert methods["freegave_online"]["relocations"] == 0  # FreeGave as published: no relocation
        # The bodies the simulator never moves (table, ground, the robot's base) are held by ours
        # from the first update (update.hold_still).
        assert methods["ours"]["still_drift_max_cm"] < 0.01 and methods["ours"]["still_speed_cm_s"] < 0.01
        # Ours' tracking, against the simulator's pose of the cube (frame 0's cube pixels attached
        # to it): the centroid within 1 cm after every update, as measured on 60-frame streams.
        assert methods["ours"]["h0"]["traj_err"] < 0.01 and methods["ours"]["h0"]["traj_err_max"] < 0.015
        assert set(methods["static"]) == set(methods["ours_field"]) == set(methods["ours_action"]) == {"h1", "h5"}  # no fitting (and no state) of their own
        assert methods["ours_action"]["h5"]["psnr"] != methods["ours"]["h5"]["psnr"]  # the links on their plan
        # ours_field moves ours' own Gaussians on through f_vel, which static holds still and ours
        # moves along their track instead.
        assert methods["ours_field"]["h5"]["traj_err"] != methods["static"]["h5"]["traj_err"]
        assert methods["ours_field"]["h5"]["traj_err"] != methods["ours"]["h5"]["traj_err"]
        assert set(methods["const_vel"]["h1"]) == {"traj_err"}  # a centre only
        assert summary["lpips"].startswith("skipped")
        # 5 updates (frames 1..5), each forecasting as far as frame 6 allows.
        assert len(summary["psnr_over_time"]["ours"]) == 5
        assert f"| {env_id} | [0] | ours | +1 (50 ms) | {methods['ours']['h1']['psnr']:.2f} |" in table
        for png in ("psnr_over_time.png", "future_frames.png", "velocity.png"):
            with Image.open(out.parent / env_id / png) as img:
                assert img.size[0] > 200 and img.size[1] > 150
    assert f"| {TASKS[0]} | ours | {combined['tasks'][TASKS[0]]['methods']['ours']['h0']['traj_err']:.4f} |" in table


def test_wm_eval_resumes_from_finished_episodes(wm_eval_run, monkeypatch):
    argv, out = wm_eval_run
    before = json.loads(out.read_text())

    def no_recording(*args, **kwargs):
        raise AssertionError("a finished episode was streamed again")

    monkeypatch.setattr(evaluation, "record_stream", no_recording)
    assert main(argv) == 0
    assert json.loads(out.read_text()) == before


@pytest.mark.parametrize("argv, line", [
    (["--methods", "ours", "oracle"], "unknown method 'oracle'; allowed: ours, ours_action, static, const_vel, freegave_online, ours_field"),
    (["--stream", "replayed"], "unknown stream 'replayed'; allowed: expert, scripted"),
    (["--stream", "scripted", "--methods", "ours_action"],
     "method 'ours_action' needs the expert's actions over the horizon; allowed with stream 'expert' and horizon <= 10, "
     "not 'scripted' and 10"),
    (["--world-model-set", "update.lambda_pointz=3"],
     "unknown setting 'update.lambda_pointz'; allowed: update.velocity_iters, update.refine_iters, "),
    (["--set", "lambda_points=3"], "unknown setting 'lambda_points'; allowed: image_size, frame_dt, "),
    (["--set", "update.lambda_points"], "invalid setting 'update.lambda_points'; allowed: KEY=VALUE, e.g. update.velocity_iters=50"),
    (["--preset", "huge"], "unknown world-model preset 'huge'; allowed: small, paper"),
    (["--env-ids", "PhysManiPickCube-v1", "PickCube-v1"], None),
])
def test_wm_eval_bad_input_is_one_line(capsys, tmp_path, monkeypatch, argv, line):
    monkeypatch.setattr(evaluation, "record_stream", lambda *a, **k: pytest.fail("streamed before checking the input"))
    assert main(["wm-eval", *argv, "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    if line is None:
        assert "PickCube-v1" in err[0]
    elif line.endswith(" "):  # the allowed settings go on: every dotted path of WorldModelConfig
        assert err[0].startswith(f"physmani-ms: error: {line}") and "update.velocity_iters" in err[0]
    else:
        assert err[0] == f"physmani-ms: error: {line}"


def test_wm_eval_bad_lpips_file_fails_before_any_streaming(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluation, "record_stream", lambda *a, **k: pytest.fail("streamed before checking the file"))
    bad = tmp_path / "weights.pth"
    bad.write_bytes(b"not a torch file")
    assert main(["wm-eval", "--lpips-weights", str(bad), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "LPIPS weights file" in err[0] and "weights.pth" in err[0]
