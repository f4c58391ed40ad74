"""The per-phase origin (``phase_origin``) on an Insert Peg demo, whose body to grasp (the ring)
is not its moving target (the peg): the samples' ``grasp_pose`` against the ring's pose in a fresh
env set to the recorded state; the origin against a float64 loop over the tokens for the grasp
probe, switched by the phase given or by the phase logit's sign, and on ``probe_stride``'s finer
cells against a float64 loop over the pixels; and training: the probes and the phase logit learn
from their own losses only (with ``grasp_probe_before``, the grasp probe from the samples before
the grasp only), and fit a batch."""

import h5py
import numpy as np
import pytest
import torch
from mani_skill.trajectory.utils import index_dict

from physmani_ms.cli import main
from physmani_ms.data.collect import collect
from physmani_ms.data.observations import batched_state
from physmani_ms.policy.config import policy_config
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.train import demo_split, make_batch
from physmani_ms.tasks.envs import make_task_env

ENV_ID = "PhysManiInsertPeg-v1"
TINY = dict(dim=12, heads=2, encoder_widths=(8, 8, 8), batch_size=2, val_every=2, checkpoint_every=2, horizon=4)
FLAGS = dict(target_weight=30.0, target_actions=True, target_condition=True, phase_origin=True)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("insert_peg_demos")
    collect(ENV_ID, 1, root, observations="keyposes", progress=False)
    return root


@pytest.fixture(scope="module")
def batch(demos):
    """Every rendered frame of the demo: step 0 and its keyposes, before and after the grasp."""
    config = policy_config("small", **FLAGS, **TINY)
    dataset = demo_split(config, demos, "train", [ENV_ID], None)
    return dataset, make_batch(dataset, list(range(len(dataset))), torch.device("cpu"), config)


def test_grasp_pose_is_the_ring_in_a_fresh_env_at_the_recorded_state(demos, batch):
    dataset, b = batch
    env = make_task_env(ENV_ID)
    try:
        env.reset(seed=0)
        task = env.unwrapped
        with h5py.File(demos / ENV_ID / "trajectory.h5", "r") as f:
            for row, (_, name, step) in enumerate(dataset.samples):
                task.set_state_dict(batched_state(index_dict(f[name]["env_states"], step)))
                np.testing.assert_allclose(b.grasp_targets[row].numpy(), task.ring.pose.raw_pose[0].numpy(), atol=1e-6)
                np.testing.assert_allclose(b.targets[row, :3].numpy(), task.peg.pose.p[0].numpy(), atol=1e-5)
    finally:
        env.close()
    assert b.grasp_sent.dtype == torch.bool and 0 < int(b.grasp_sent.sum()) < len(b.grasp_sent)  # both phases
    assert (b.grasp_targets[:, :3] - b.targets[:, :3]).norm(dim=-1).min() > 0.05  # two bodies apart


def _softmax_location(tokens, pos, mask, key, query, dim):
    """The float64 loop: valid tokens' positions weighted by softmax(key(token) . query / sqrt(D))."""
    weight, bias = key.weight.double().numpy(), key.bias.double().numpy()
    query = query.double().numpy()
    scores = np.array([(weight @ tokens[i] + bias) @ query / np.sqrt(dim) for i in range(len(tokens)) if mask[i]])
    shares = np.exp(scores - scores.max()) / np.exp(scores - scores.max()).sum()
    return (shares[:, None] * pos[mask]).sum(0)


def test_the_origin_is_the_phase_body_located_by_its_own_probe(batch):
    _, b = batch
    torch.manual_seed(0)
    config = policy_config("small", **FLAGS, **TINY)
    model = ActionPolicy(config).eval()
    with torch.no_grad():
        given = model.context(b.obs, b.instructions, b.grasp_sent)
        tokens, pos, mask = given["tokens"].double().numpy(), given["pos"].double().numpy(), given["mask"].numpy()
        for row in range(tokens.shape[0]):
            grasp = _softmax_location(tokens[row], pos[row], mask[row], model.grasp_key, model.grasp_query, config.dim)
            target = _softmax_location(tokens[row], pos[row], mask[row], model.target_key, model.target_query, config.dim)
            np.testing.assert_allclose(given["grasp"][row].numpy(), grasp, atol=1e-5)
            np.testing.assert_allclose(given["origin"][row].numpy(), target if b.grasp_sent[row] else grasp, atol=1e-5)
        # without a given phase, the logit's sign picks: pushed to either side by its output bias
        for bias, body in ((50.0, "target"), (-50.0, "grasp")):
            model.phase_out[-1].bias.fill_(bias)
            ctx = model.context(b.obs, b.instructions)
            torch.testing.assert_close(ctx["origin"], ctx[body])


def _cells(xyz, valid, stride):
    """The float64 loop: per camera and ``stride`` x ``stride`` pixel cell (row-major), the mean of
    its valid pixels' points and whether it has any."""
    cameras, height, width = valid.shape
    positions, masks = [], []
    for camera in range(cameras):
        for y in range(0, height, stride):
            for x in range(0, width, stride):
                inside = valid[camera, y:y + stride, x:x + stride]
                points = xyz[camera, y:y + stride, x:x + stride][inside]
                positions.append(points.mean(0) if len(points) else np.zeros(3))
                masks.append(len(points) > 0)
    return np.array(positions), np.array(masks)


def test_a_finer_probe_grid_locates_on_pixel_cells(batch):
    """``probe_stride=4``: each 4 px cell's features are its 8 px token's plus the 1x1 lateral of
    the encoder's stride-4 stage (here set off zero), its position its valid pixels' mean point."""
    _, b = batch
    torch.manual_seed(0)
    config = policy_config("small", **FLAGS, **TINY, probe_stride=4)
    model = ActionPolicy(config).eval()
    assert float(model.probe_lateral.weight.abs().max()) == 0.0  # starts on the tokens' features
    model.requires_grad_(False)
    with torch.no_grad():
        model.probe_lateral.weight.normal_(0, 0.5)
        model.probe_lateral.bias.normal_(0, 0.5)
        ctx = model.context(b.obs, b.instructions, b.grasp_sent)
        cams, height, width = b.obs.rgb.shape[1:4]
        rgb = b.obs.rgb.reshape(-1, height, width, 3).permute(0, 3, 1, 2).contiguous().float() / 255
        stage = model.encoder.features_and_stages(rgb)[1][1].double().numpy()  # [B*C, w1, H/4, W/4]
    lateral_w = model.probe_lateral.weight[:, :, 0, 0].double().numpy()
    lateral_b = model.probe_lateral.bias.double().numpy()
    tokens = ctx["tokens"].double().numpy()
    h8, w8 = height // 8, width // 8
    for row in range(len(b.instructions)):
        pos, mask = _cells(b.obs.xyz[row].double().numpy(), b.obs.valid[row].numpy(), 4)
        features = []
        for camera in range(cams):
            for y in range(height // 4):
                for x in range(width // 4):
                    token = tokens[row, camera * h8 * w8 + (y // 2) * w8 + x // 2]
                    features.append(token + lateral_w @ stage[row * cams + camera, :, y, x] + lateral_b)
        features = np.array(features)
        grasp = _softmax_location(features, pos, mask, model.grasp_key, model.grasp_query, config.dim)
        target = _softmax_location(features, pos, mask, model.target_key, model.target_query, config.dim)
        np.testing.assert_allclose(ctx["grasp"][row].numpy(), grasp, atol=1e-5)
        np.testing.assert_allclose(ctx["target"][row].numpy(), target, atol=1e-5)


def test_probes_and_phase_learn_from_their_own_losses_and_fit_a_batch(batch):
    _, b = batch
    torch.manual_seed(0)
    model = ActionPolicy(policy_config("small", **FLAGS, **TINY)).train()
    noise = lambda: model.draw_noise(len(b.instructions), torch.Generator().manual_seed(0))  # noqa: E731
    # the action loss alone (no body labels) trains neither probe
    loss, parts = model(b.obs, b.instructions, b.waypoints, noise(), grasp_sent=b.grasp_sent)
    assert "grasp" not in parts and "target" not in parts and "phase" in parts
    loss.backward()
    for probe in (model.grasp_query, model.target_query):
        assert probe.grad is None or float(probe.grad.abs().max()) == 0.0
    model.zero_grad()
    labels = (b.targets[:, :3], b.grasp_targets[:, :3], b.grasp_sent)

    def errors():  # the located ring's distance (m) and the phase BCE, at inference (no phase given)
        with torch.no_grad():
            ctx = model.context(b.obs, b.instructions)
            return (float((ctx["grasp"] - labels[1]).norm(dim=-1).mean()),
                    float(torch.nn.functional.binary_cross_entropy_with_logits(ctx["phase_logit"], labels[2].float())))

    grasp_before, phase_before = errors()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(150):
        optimizer.zero_grad()
        loss, parts = model(b.obs, b.instructions, b.waypoints, noise(), None, *labels)
        loss.backward()
        optimizer.step()
    assert {"grasp", "target", "phase"} <= set(parts)
    grasp_after, phase_after = errors()
    assert grasp_after < 0.5 * grasp_before and phase_after < 0.5 * phase_before


def test_phase_origin_without_target_actions_is_one_line(tmp_path, capsys):
    assert main(["train", "--set", "phase_origin=true", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "phase_origin needs target_actions; invalid target_actions False" in err


def test_the_grasp_probe_before_the_grasp_learns_on_those_samples_only(batch):
    """``grasp_probe_before``: the grasp loss is the mean L1 (per axis) of the located ring over the
    samples before the grasp; the labels after it do not change it."""
    _, b = batch
    torch.manual_seed(0)
    model = ActionPolicy(policy_config("small", **FLAGS, **TINY, grasp_probe_before=True)).eval()
    noise = model.draw_noise(len(b.instructions), torch.Generator().manual_seed(0))
    labels = b.grasp_targets[:, :3].clone()
    with torch.no_grad():
        located = model.context(b.obs, b.instructions, b.grasp_sent)["grasp"].double().numpy()
        _, parts = model(b.obs, b.instructions, b.waypoints, noise, None, b.targets[:, :3], labels, b.grasp_sent)
        labels[b.grasp_sent] += 1.0  # a metre off, after the grasp only
        _, moved = model(b.obs, b.instructions, b.waypoints, noise, None, b.targets[:, :3], labels, b.grasp_sent)
    before = ~b.grasp_sent.numpy()
    expected = np.abs(located[before] - b.grasp_targets[before, :3].double().numpy()).mean()
    assert parts["grasp"] == pytest.approx(expected, rel=1e-5)
    assert moved["grasp"] == pytest.approx(parts["grasp"], rel=1e-6)


@pytest.mark.parametrize("flags, bad", [
    (["grasp_probe_before=true"], "grasp_probe_before needs phase_origin"),
    (["target_weight=30", "probe_stride=3"], "invalid probe_stride 3"),
    (["probe_stride=4"], "invalid probe_stride 4 (token_stride 8, target_weight 0.0"),
])
def test_a_bad_probe_setting_is_one_line(tmp_path, capsys, flags, bad):
    assert main(["train", "--set", *flags, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and bad in err and "allowed: " in err
