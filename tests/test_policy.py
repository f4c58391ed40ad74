"""The timed-action policy: rotations against scipy, 3D RoPE against its closed form, density sampling
against brute force, the demo keyframe against the live point-cloud observation at the same env
state, the flow integration against an exact straight-line velocity, and training: a resumed run
ends with the weights of an uninterrupted one, and the loss falls on a batch it fits."""

import json

import gymnasium as gym
import h5py
import numpy as np
import pytest
import sapien
import torch
from mani_skill.trajectory.utils import index_dict
from scipy.spatial.transform import Rotation

from conftest import copy_demos
from physmani_ms.cli import main
from physmani_ms.data.dataset import DemoDataset
from physmani_ms.policy.config import OFFSET_SCALE, policy_config
from physmani_ms.policy.layers import density_sample, rope_3d
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.observation import from_keyframe, from_pointcloud_obs
from physmani_ms.rotations import matrix_to_quat, quat_to_6d, sixd_to_quat
from physmani_ms.policy.checkpoint import load_checkpoint
from physmani_ms.policy.train import demo_split, make_batch, train

ENV_ID = "PhysManiPickCube-v1"
TINY = dict(dim=12, heads=2, encoder_widths=(8, 8, 8), batch_size=2, val_every=2, checkpoint_every=2, horizon=4)


@pytest.fixture(scope="module")
def dataset(pickcube_demos, tmp_path_factory):
    return copy_demos(pickcube_demos, tmp_path_factory, "policy_demos")


def _wxyz(rotation: Rotation) -> np.ndarray:
    return np.roll(rotation.as_quat(), 1, axis=-1)  # scipy is xyzw


def test_rotations_match_scipy():
    rotations = Rotation.random(64, random_state=0)
    q = torch.tensor(_wxyz(rotations))
    matrices = rotations.as_matrix()
    sixd = quat_to_6d(q).numpy()
    np.testing.assert_allclose(sixd, np.concatenate([matrices[:, :, 0], matrices[:, :, 1]], axis=1), atol=1e-12)
    back = sixd_to_quat(torch.tensor(sixd) * 3.0).numpy()  # any scale: Gram-Schmidt normalises
    np.testing.assert_allclose(np.abs((back * _wxyz(rotations)).sum(1)), 1.0, atol=1e-9)
    assert (matrix_to_quat(torch.tensor(matrices))[:, 0] >= 0).all()


def test_rope_is_the_closed_form_rotation_and_relative():
    torch.manual_seed(0)
    d = 12
    x, pos = torch.randn(1, 1, d, dtype=torch.float64), torch.randn(1, 1, 3, dtype=torch.float64)
    out = rope_3d(x, pos)[0, 0]
    for axis in range(3):
        for i in range(d // 6):
            angle = pos[0, 0, axis] * 10000 ** (-2 * i / (d // 3))
            a, b = x[0, 0, axis * (d // 3) + 2 * i], x[0, 0, axis * (d // 3) + 2 * i + 1]
            expected = torch.stack([a * torch.cos(angle) - b * torch.sin(angle), a * torch.sin(angle) + b * torch.cos(angle)])
            torch.testing.assert_close(out[axis * (d // 3) + 2 * i: axis * (d // 3) + 2 * i + 2], expected)
    q, k = torch.randn(1, 5, d, dtype=torch.float64), torch.randn(1, 7, d, dtype=torch.float64)
    pq, pk, shift = torch.randn(1, 5, 3, dtype=torch.float64), torch.randn(1, 7, 3, dtype=torch.float64), torch.randn(3)
    scores = rope_3d(q, pq) @ rope_3d(k, pk).transpose(1, 2)
    shifted = rope_3d(q, pq + shift) @ rope_3d(k, pk + shift).transpose(1, 2)
    torch.testing.assert_close(scores, shifted)


def test_density_sampling_matches_brute_force():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(2, 40, 5))
    features[0, :10] *= 4.0  # a spread-out group: the sparsest
    valid = rng.random((2, 40)) > 0.2
    picked = density_sample(torch.tensor(features), torch.tensor(valid), 12, 4).numpy()
    for b in range(2):
        scores = {}
        for i in np.flatnonzero(valid[b]):
            others = [j for j in np.flatnonzero(valid[b]) if j != i]
            dists = sorted(np.linalg.norm(features[b, i] - features[b, j]) for j in others)
            scores[i] = np.mean(dists[:4])
        expected = sorted(scores, key=lambda i: (-scores[i], i))[:12]
        assert list(picked[b]) == expected


def _batched(value):
    return {k: _batched(v) for k, v in value.items()} if isinstance(value, dict) else np.asarray(value)[None]


def test_a_keyframe_equals_the_live_point_cloud_observation(dataset):
    """The dataset's keyframe, unprojected, against ``obs_mode="pointcloud"`` of a live env set
    to the same recorded env state."""
    sample = DemoDataset(dataset, "train", history=3)[1]
    ours = from_keyframe(sample)
    task_dir = dataset / ENV_ID
    episodes = json.loads((task_dir / "trajectory.json").read_text())["episodes"]
    name = next(f"traj_{ep['episode_id']}" for ep in episodes if ep["episode_seed"] == sample["seed"])
    with h5py.File(task_dir / "trajectory.h5", "r") as f:
        state = index_dict(f[name]["env_states"], sample["step"])
    env = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        env.reset(seed=sample["seed"])
        env.unwrapped.set_state_dict(_batched(state))
        live = from_pointcloud_obs(env.unwrapped.get_obs())
    finally:
        env.close()
    assert live.xyz.shape == ours.xyz.shape == (1, 4, 128, 128, 3)
    both = live.valid & ours.valid
    assert (live.valid == ours.valid).float().mean() > 0.995
    assert (ours.xyz[both] - live.xyz[both]).abs().max() < 2e-3  # the depth's 1 mm quantisation
    assert torch.equal(ours.rgb, live.rgb)  # the scene's colours too, drawn at the seed's reset
    assert (ours.segmentation == live.segmentation).float().mean() > 0.995
    np.testing.assert_allclose(live.proprio[0, -1].numpy(), ours.proprio[0, -1].numpy(), atol=1e-3)


def test_a_state_observation_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^expected obs_mode='pointcloud' observations; got keys"):
        from_pointcloud_obs({"agent": {}, "extra": {}})


@pytest.mark.parametrize("action, relative, target", [
    ("chunk", False, False), ("keypose", False, False), ("chunk", True, False), ("chunk", True, True)])
def test_flow_integration_lands_on_the_target_of_an_exact_velocity(monkeypatch, action, relative, target):
    """With the velocity of the straight path from a known x_0 (v = (x_t - x_0) / t, which is
    eps - x_0 along x_t = (1 - t) x_0 + t eps), ten Euler steps from noise end at x_0: every
    waypoint comes back at its world position and rotation (also from actions relative to a
    turned TCP, or to a located target away from it), a chunk at offsets 1 ... J and a keypose
    at the offset its readout gives (11.4 steps -> 11)."""
    model = ActionPolicy(policy_config("small", action=action, relative_actions=relative, target_actions=target,
                                       target_weight=30.0 if target else 0.0, **TINY))
    tcp = torch.tensor([[0.05, 0.1, 0.3, *_wxyz(Rotation.from_euler("xyz", [3.0, 0.2, -1.0]))]], dtype=torch.float32)
    origin = torch.tensor([[0.12, -0.15, 0.03]]) if target else tcp[:, :3]
    j = 4 if action == "chunk" else 1
    rotations = Rotation.from_euler("xyz", [[0.3, -0.5, 2.0 + 0.2 * i] for i in range(j)])
    waypoints = torch.tensor([[[0.1 + 0.01 * i, -0.2, 0.15, *_wxyz(rotations[i]), float(i % 2)] for i in range(j)]],
                             dtype=torch.float32)
    x0 = model.encode_action(waypoints, tcp, origin)

    def exact(ctx, x_t, t):
        offset = None if action == "chunk" else torch.full((x_t.shape[0],), 11.4 / OFFSET_SCALE)
        return (x_t - x0) / t[:, None, None], 10 * (waypoints[..., 7] - 0.5).expand(x_t.shape[0], -1), offset

    monkeypatch.setattr(model, "context", lambda obs, instructions: {"tcp": tcp, "origin": origin})
    monkeypatch.setattr(model, "predict", exact)
    obs = type("Obs", (), dict(rgb=torch.zeros(1), xyz=torch.zeros(1)))()
    out, offsets = model.select_action(obs, ["pick up the cube"], torch.Generator().manual_seed(0))
    assert out.shape == (1, j, 8)
    np.testing.assert_allclose(out[0, :, :3].numpy(), waypoints[0, :, :3].numpy(), atol=1e-5)
    dots = np.abs((out[0, :, 3:7].numpy() * waypoints[0, :, 3:7].numpy()).sum(-1))
    np.testing.assert_allclose(dots, 1, atol=1e-6)
    assert torch.equal(out[0, :, 7], waypoints[0, :, 7])
    assert offsets.tolist() == ([[1, 2, 3, 4]] if action == "chunk" else [[11]])


def _weights(path):
    return load_checkpoint(path)["model"]


def test_a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(dataset, tmp_path):
    config = policy_config("small", steps=4, **TINY)
    train(config, dataset, [ENV_ID], tmp_path / "whole", progress=False)
    train(config, dataset, [ENV_ID], tmp_path / "killed", progress=False, stop_after=3)  # last.pt at step 2
    assert load_checkpoint(tmp_path / "killed" / "last.pt")["step"] == 2
    train(config, dataset, [ENV_ID], tmp_path / "killed", resume=True, progress=False)
    whole, resumed = _weights(tmp_path / "whole" / "last.pt"), _weights(tmp_path / "killed" / "last.pt")
    assert whole.keys() == resumed.keys()
    for name in whole:
        assert torch.equal(whole[name], resumed[name]), name
    log = json.loads((tmp_path / "killed" / "log.json").read_text())
    assert [e["step"] for e in log["train"]] == [1, 2, 3, 4] and (tmp_path / "killed" / "loss.png").exists()
    assert sorted(p.name for p in (tmp_path / "killed" / "checkpoints").glob("*.pt")) == ["step_0000002.pt", "step_0000004.pt"]
    with pytest.raises(ValueError, match="trained with another dim"):
        train(policy_config("small", steps=4, **dict(TINY, dim=24)), dataset, [ENV_ID], tmp_path / "killed", resume=True,
              progress=False)
    with pytest.raises(ValueError, match="trained with another train samples"):  # --extra-data adds samples
        train(config, dataset, [ENV_ID], tmp_path / "killed", resume=True, progress=False, extra_data=[dataset])


@pytest.mark.parametrize("stride", [8, 4])
def test_scene_tokens_sit_at_the_mean_of_their_pixels_points(dataset, stride):
    """Each scene token's position is the mean of the valid points of its stride x stride pixel
    block, and it is masked where the block has none: against a loop over the blocks in float64."""
    config = policy_config("small", token_stride=stride, **TINY)
    batch = make_batch(demo_split(config, dataset, "train", [ENV_ID], None), [0, 1], torch.device("cpu"))
    with torch.no_grad():
        _, pos, mask, _, _, _ = ActionPolicy(config).encode_scene(batch.obs, batch.instructions)
    xyz, valid = batch.obs.xyz.double().numpy(), batch.obs.valid.numpy()
    b, cameras, height, width, _ = xyz.shape
    expected_pos, expected_mask = [], []
    for row in range(b):
        for camera in range(cameras):
            for i in range(0, height, stride):
                for j in range(0, width, stride):
                    keep = valid[row, camera, i:i + stride, j:j + stride]
                    points = xyz[row, camera, i:i + stride, j:j + stride][keep]
                    expected_mask.append(len(points) > 0)
                    expected_pos.append(points.mean(0) if len(points) else np.zeros(3))
    expected_pos, expected_mask = np.array(expected_pos).reshape(b, -1, 3), np.array(expected_mask).reshape(b, -1)
    assert pos.shape[1] == cameras * (height // stride) * (width // stride)
    np.testing.assert_array_equal(mask.numpy(), expected_mask)
    np.testing.assert_allclose(pos.numpy()[expected_mask], expected_pos[expected_mask], atol=1e-5)


@pytest.mark.parametrize("head, action, stride, target_weight", [
    ("flow", "chunk", 8, 0.0), ("ddpm", "keypose", 8, 0.0), ("flow", "chunk", 4, 0.0), ("flow", "chunk", 8, 30.0)])
def test_training_fits_a_batch(dataset, head, action, stride, target_weight):
    """The loss on one fixed batch of two samples, with fixed noise, falls by more than half in 60 steps, with
    either head over the same trunk, for a chunk of waypoints and for a keypose with its offset,
    with 4 px tokens (self-attention over as many sampled tokens as at 8 px), and with the target
    probe read by the head's condition, whose located target then comes within half its first
    distance of the cube's recorded position."""
    torch.manual_seed(0)
    config = policy_config("small", head=head, action=action, token_stride=stride, target_weight=target_weight,
                           target_condition=target_weight > 0, sample_fraction=0.25 * (stride / 8) ** 2, **TINY)
    model = ActionPolicy(config)
    batch = make_batch(demo_split(config, dataset, "train", [ENV_ID], None), [0, 1], torch.device("cpu"), config)
    assert batch.waypoints.shape == (2, 4 if action == "chunk" else 1, 8)
    assert (batch.targets is None) == (target_weight == 0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    cube = None if batch.targets is None else batch.targets[:, :3]

    def loss():
        noise = model.draw_noise(2, torch.Generator().manual_seed(0))
        return model(batch.obs, batch.instructions, batch.waypoints, noise, batch.offsets, cube)

    def target_error():
        return float((model.locate_target(model.context(batch.obs, batch.instructions)) - cube).norm(dim=-1).mean())

    with torch.no_grad():
        before, parts = loss()
        located_before = target_error() if target_weight else None
    assert ("offset" in parts) == (action == "keypose") and ("target" in parts) == (target_weight > 0)
    for _ in range(60):
        optimizer.zero_grad()
        loss()[0].backward()
        optimizer.step()
    with torch.no_grad():
        assert float(loss()[0]) < 0.5 * float(before)
        if target_weight:
            assert target_error() < 0.5 * located_before


def test_the_condition_holds_the_located_target_offset_from_the_tcp(dataset):
    """With ``target_condition``, the head's condition is the one without it plus the condition
    MLP of the located target's offset from the TCP / relative_scale, the located target being
    the softmax over valid tokens of key . query / sqrt(D) weighting their positions: against a
    float64 loop over the tokens."""
    torch.manual_seed(0)
    config = policy_config("small", target_weight=30.0, target_condition=True, **TINY)
    model = ActionPolicy(config).eval()
    batch = make_batch(demo_split(config, dataset, "train", [ENV_ID], None), [0, 5], torch.device("cpu"), config)
    with torch.no_grad():
        ctx = model.context(batch.obs, batch.instructions)
        target_in, model.target_in = model.target_in, None
        plain = model.context(batch.obs, batch.instructions)["condition"]
        model.target_in = target_in
        weight, bias = model.target_key.weight.double().numpy(), model.target_key.bias.double().numpy()
        query = model.target_query.double().numpy()
        tokens, pos, mask = ctx["tokens"].double().numpy(), ctx["pos"].double().numpy(), ctx["mask"].numpy()
        for row in range(tokens.shape[0]):
            scores = np.array([(weight @ tokens[row, i] + bias) @ query / np.sqrt(config.dim)
                               for i in range(tokens.shape[1]) if mask[row, i]])
            shares = np.exp(scores - scores.max()) / np.exp(scores - scores.max()).sum()
            located = (shares[:, None] * pos[row][mask[row]]).sum(0)
            np.testing.assert_allclose(ctx["target"][row].numpy(), located, atol=1e-5)
            offset = torch.tensor((located - ctx["tcp"][row, :3].double().numpy()) / config.relative_scale)
            torch.testing.assert_close(ctx["condition"][row], plain[row] + target_in(offset.float()), atol=1e-5, rtol=1e-5)


def test_target_actions_start_at_the_located_target_and_do_not_train_it(dataset):
    """With ``target_actions``, the head's target positions are the waypoints' offsets from the
    located target / relative_scale (checked in float64 against the labels), the rotations stay
    turns from the TCP's, a sampled chunk moves rigidly with the located target, and the action
    loss alone sends no gradient into the probe (the head reads it detached, as origin and in
    the condition)."""
    torch.manual_seed(0)
    config = policy_config("small", target_weight=30.0, target_actions=True, target_condition=True, **TINY)
    model = ActionPolicy(config).eval()
    batch = make_batch(demo_split(config, dataset, "train", [ENV_ID], None), [0, 5], torch.device("cpu"), config)
    ctx = model.context(batch.obs, batch.instructions)
    located = model.locate_target(ctx)
    torch.testing.assert_close(ctx["origin"], located.detach())
    x0 = model.encode_action(batch.waypoints, ctx["tcp"], ctx["origin"])
    expected = (batch.waypoints[..., :3].double() - located.detach().double()[:, None]) / config.relative_scale
    np.testing.assert_allclose(x0[..., :3].detach().numpy(), expected.numpy(), atol=1e-5)
    tcp_frame = model.encode_action(batch.waypoints, ctx["tcp"])
    torch.testing.assert_close(x0[..., 3:], tcp_frame[..., 3:])
    shift = torch.tensor([[0.03, -0.02, 0.01], [-0.01, 0.04, 0.0]])
    x = torch.randn(2, x0.shape[1], x0.shape[2], generator=torch.Generator().manual_seed(1))
    moved = model.decode_action(x, ctx["tcp"], ctx["origin"] + shift) - model.decode_action(x, ctx["tcp"], ctx["origin"])
    torch.testing.assert_close(moved[..., :3], shift[:, None].expand(-1, x.shape[1], -1))
    assert moved[..., 3:].abs().max() == 0
    model.train()
    loss, parts = model(batch.obs, batch.instructions, batch.waypoints, model.draw_noise(2, torch.Generator().manual_seed(0)))
    assert "target" not in parts
    loss.backward()
    assert model.target_query.grad is None or float(model.target_query.grad.abs().max()) == 0.0
    assert float(model.position_out[-1].weight.grad.abs().max()) > 0


@pytest.mark.parametrize("argv, needle", [
    (["--preset", "huge"], "invalid preset 'huge'; allowed: small, paper"),
    (["--dynamics", "psychic"], "invalid dynamics 'psychic'; allowed: none, oracle, world_model"),
    (["--head", "gan"], "invalid head 'gan'; allowed: flow, ddpm"),
    (["--dynamics", "world_model", "--world-model-preset", "huge"], "unknown world-model preset 'huge'; allowed: small, paper"),
    (["--dynamics", "world_model", "--world-model-set", "update.velocity_iters=many"],
     "invalid value 'many' for 'update.velocity_iters'; allowed: int"),
    (["--world-model-set", "known_poses=true"], "--world-model-preset and --world-model-set apply to --dynamics world_model, not 'none'"),
    (["--data", "/nonexistent/demos"], "dataset folder '/nonexistent/demos' does not exist"),
    (["--set", "lr=fast"], "invalid value 'fast' for 'lr'; allowed: float"),
    (["--action", "dance"], "invalid action 'dance'; allowed: chunk, keypose"),
    (["--set", "token_stride=2"], "invalid token_stride 2; allowed: 4, 8"),
    (["--set", "target_condition=true"], "target_condition needs the target probe; invalid target_weight 0.0"),
    (["--set", "target_actions=true"], "target_actions needs the target probe and relative actions; invalid target_weight 0.0"),
    (["--preset", "paper", "--init", "stage1.pt"], "--preset 'paper' applies to stage 1; stage 2 (--init) takes its backbone's"),
])
def test_bad_train_input_is_one_line(argv, needle, tmp_path, capsys):
    assert main(["train", *argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err


def test_a_task_not_in_the_dataset_is_one_line(dataset, tmp_path, capsys):
    assert main(["train", "--data", str(dataset), "--env-ids", "PhysManiInsertPeg-v1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no data for 'PhysManiInsertPeg-v1'" in err


def test_a_checkpoint_is_refused_for_a_task_it_was_not_trained_on(dataset, tmp_path, capsys):
    train(policy_config("small", steps=2, **TINY), dataset, [], tmp_path / "run", progress=False)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["tasks"] == [ENV_ID]
    checkpoint = str(tmp_path / "run" / "last.pt")
    assert main(["eval", "--policy", checkpoint, "--env-ids", "PhysManiInsertPeg-v1",
                 "--json", str(tmp_path / "e.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"was trained on {ENV_ID}, not 'PhysManiInsertPeg-v1'" in err
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert main(["eval", "--policy", str(tmp_path / "bad.pt"), "--json", str(tmp_path / "f.json")]) == 2
    assert "is not a physmani-ms policy checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("action", ["chunk", "keypose"])
def test_policy_errors_are_the_closed_form_offsets(dataset, monkeypatch, action):
    """A policy that answers every waypoint moved by 3 cm along x, turned by 10 deg about z, with
    the gripper flipped and (keypose) its offset 2 steps late: 3 cm, 10 deg and 0% openness at
    every waypoint index, and 2 steps."""
    from physmani_ms.policy import train as train_module

    config = policy_config("small", action=action, **TINY)
    val = demo_split(config, dataset, "train", [ENV_ID], None)
    targets = {}
    turn = Rotation.from_euler("z", 10, degrees=True)

    def answer(obs, instructions, generator=None):
        target, offsets = targets["batch"].waypoints, targets["batch"].offsets
        turned = (turn * Rotation.from_quat(np.roll(target[..., 3:7].reshape(-1, 4).numpy(), -1, axis=-1))).as_quat()
        q = torch.tensor(np.roll(turned, 1, axis=-1).reshape(*target.shape[:2], 4), dtype=torch.float32)
        moved = torch.cat([target[..., :3] + torch.tensor([0.03, 0, 0]), q, 1 - target[..., 7:]], dim=-1)
        k = torch.arange(1, 5).expand(len(target), -1) if offsets is None else offsets[:, None] + 2
        return moved, k

    real_batch = train_module.make_batch

    def spy(dataset_, indices, device, config_=None):
        batch = real_batch(dataset_, indices, device, config_)
        targets["batch"] = batch
        return batch

    monkeypatch.setattr(train_module, "make_batch", spy)
    model = type("Stub", (), dict(select_action=staticmethod(answer), config=config))()
    errors = train_module.policy_errors(model, val, list(range(len(val))), 2, torch.device("cpu"))
    assert errors["samples"] == len(val)
    assert errors["position_cm"] == pytest.approx(3.0, abs=1e-4)
    assert errors["rotation_deg"] == pytest.approx(10.0, abs=1e-2)
    np.testing.assert_allclose(errors["per_waypoint"]["position_cm"], 3.0, atol=1e-4)
    assert len(errors["per_waypoint"]["rotation_deg"]) == (4 if action == "chunk" else 1)
    assert errors["openness"] == 0.0
    assert ("offset_steps" in errors) == (action == "keypose")
    if action == "keypose":
        assert errors["offset_steps"] == 2.0


def test_future_aware_tokens_see_only_their_neighbourhood():
    """Tokens with no Gaussian within the radius get zero; the Gaussians' order does not matter;
    without velocities (Table 4's ablation) the components do not matter, with them they do."""
    from physmani_ms.policy.future_aware import FutureAwareModule

    torch.manual_seed(0)
    tokens = torch.tensor([[[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    gaussians = torch.rand(1, 40, 3) * 0.1 - 0.05
    comps = torch.randn(1, 40, 6)
    module = FutureAwareModule(12, 2, neighbours=8, radius=0.1).eval()
    out = module(tokens, gaussians, comps)
    assert out[0, 2].abs().max() == 0 and out[0, :2].abs().max() > 0
    order = torch.randperm(40)
    torch.testing.assert_close(module(tokens, gaussians[:, order], comps[:, order]), out)
    assert (module(tokens, gaussians, comps * 2) - out).abs().max() > 1e-4
    offsets_only = FutureAwareModule(12, 2, neighbours=8, radius=0.1, use_velocity=False).eval()
    torch.testing.assert_close(offsets_only(tokens, gaussians, comps), offsets_only(tokens, gaussians, comps * 2))


def test_oracle_features_follow_the_sled(dataset):
    """The cached components of the points on Pick Cube's sled, at a keyframe, give the sled's
    velocity: the finite difference of those points' positions between the recorded env
    states of that step and the next (over 50 ms)."""
    from physmani_ms.policy.features import load_features, write_oracle_features

    task_dir = dataset / ENV_ID
    write_oracle_features(task_dir, 4096, progress=False)
    env = gym.make(ENV_ID, obs_mode="state", render_backend="none")
    try:
        env.reset(seed=0)
        carrier = env.unwrapped.fixture_carrier
        sled_id = int(carrier.per_scene_id[0])
        with h5py.File(task_dir / "observations.h5", "r") as obs, h5py.File(task_dir / "trajectory.h5", "r") as trajs:
            step = int(obs["traj_0"]["step"][0])
            frame = {k: obs["traj_0"][k][0] for k in ("rgb", "depth", "segmentation", "intrinsic_cv", "extrinsic_cv")}
            states = [index_dict(trajs["traj_0"]["env_states"], s) for s in (step, step + 1)]
        gaussians, comps = load_features(task_dir, "traj_0", step)
        # which of the cached Gaussians lie on the sled: the pixel they came from
        cloud = from_keyframe(dict(frame, proprio_history=np.zeros((1, 8))))
        on_sled = cloud.segmentation.reshape(-1) == sled_id
        sled_points = cloud.xyz.reshape(-1, 3)[on_sled]
        picked = torch.cdist(gaussians, sled_points).min(dim=1).values < 1e-6
        assert picked.sum() > 5
        poses = []
        for state in states:
            env.unwrapped.set_state_dict(_batched(state))
            poses.append(carrier.pose.sp)
        local = [poses[0].inv() * sapien.Pose(p=p.numpy().astype(np.float64)) for p in gaussians[picked]]
        measured = np.stack([((poses[1] * q).p - (poses[0] * q).p) / 0.05 for q in local])
        w = comps[picked][:, [5, 4, 3]].numpy()
        predicted = comps[picked][:, :3].numpy() + np.cross(w, gaussians[picked].numpy())
        assert np.linalg.norm(measured, axis=1).mean() > 0.01
        np.testing.assert_allclose(predicted, measured, atol=0.1 * np.linalg.norm(measured, axis=1).max() + 1e-3)
    finally:
        env.close()


def test_stage_two_starts_from_the_backbone_with_the_inherited_at_a_tenth(dataset, tmp_path):
    """Stage 2's inherited parameters train at a tenth of the rate, the new ones at the rate; a
    warmup of 4 steps has both at 2/4 of theirs after step 2."""
    config = policy_config("small", steps=2, **TINY)
    train(config, dataset, [ENV_ID], tmp_path / "stage1", progress=False)
    stage2 = policy_config("small", steps=1, warmup_steps=0, dynamics="oracle", dynamics_points=256, **TINY)
    train(stage2, dataset, [ENV_ID], tmp_path / "stage2", progress=False, init=tmp_path / "stage1" / "last.pt")
    state = load_checkpoint(tmp_path / "stage2" / "last.pt")
    groups = state["optimizer"]["param_groups"]
    lrs = sorted({round(g["lr"], 10) for g in groups})
    assert lrs == [round(stage2.lr / 10, 10), round(stage2.lr, 10)]
    # The command line's stage 2 takes the backbone's settings (TINY's shape here: the preset's
    # would not load), with the flags given over them.
    assert main(["train", "--data", str(dataset), "--env-ids", ENV_ID, "--init", str(tmp_path / "stage1" / "last.pt"),
                 "--dynamics", "oracle", "--steps", "2", "--set", "warmup_steps=4", "dynamics_points=256",
                 "--out", str(tmp_path / "warm")]) == 0
    warm = load_checkpoint(tmp_path / "warm" / "last.pt")
    assert warm["config"] == {**config.to_dict(), "dynamics": "oracle", "steps": 2, "warmup_steps": 4, "dynamics_points": 256}
    lr = config.lr
    assert sorted({round(g["lr"], 10) for g in warm["optimizer"]["param_groups"]}) == [round(lr / 20, 10), round(lr / 2, 10)]
    backbone = load_checkpoint(tmp_path / "stage1" / "last.pt")["model"]
    assert any(k.startswith("future.") for k in state["model"]) and not any(k.startswith("future.") for k in backbone)
    with pytest.raises(ValueError, match="stage 2 starts from a dynamics='none' backbone; it is dynamics='oracle'"):
        train(policy_config("small", steps=1, dynamics="oracle", dynamics_points=256, **TINY), dataset, [ENV_ID],
              tmp_path / "stage3", progress=False, init=tmp_path / "stage2" / "last.pt")


def test_a_corrupt_feature_cache_is_one_line(dataset, tmp_path):
    from physmani_ms.policy.features import CACHE, load_features, write_oracle_features

    import shutil

    task_dir = tmp_path / ENV_ID
    shutil.copytree(dataset / ENV_ID, task_dir)
    path = write_oracle_features(task_dir, 256, progress=False)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(ValueError) as err:
        load_features(task_dir, "traj_0", 0)
    assert "\n" not in str(err.value) and f"corrupt feature cache {str(task_dir / CACHE)!r}" in str(err.value)


def _unprojected(depth_mm: np.ndarray, K: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """[H, W, 3] world points of one OpenCV camera's depth image (mm), by inverting its pinhole
    model pixel by pixel at the pixel centres: the test's own reference, in float64."""
    h, w = depth_mm.shape
    pixels = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2)
    rays = np.linalg.solve(K, np.concatenate([pixels, np.ones((len(pixels), 1))], 1).T).T  # z = 1
    cam = rays * (depth_mm.reshape(-1, 1) / 1000.0)
    world_from_cam = np.linalg.inv(np.vstack([extrinsic, [0, 0, 0, 1]]))
    return (cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]).reshape(h, w, 3)


def test_select_action_takes_the_pointcloud_observation_dict_as_it_is():
    """``gym.make(id, obs_mode="pointcloud")``'s dict goes straight in, and gives the chunk of
    its ``PolicyObservation`` (current TCP as the history) under the same noise. That observation
    is the scene's: its points are those of the same state's RGB-D images, unprojected here, and
    its colours and ids are theirs."""
    model = ActionPolicy(policy_config("small", **TINY)).eval()
    env = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    images = gym.make(ENV_ID, obs_mode="rgb+depth+segmentation", control_mode="pd_joint_pos")
    try:
        obs, _ = env.reset(seed=0)
        rendered, _ = images.reset(seed=0)
    finally:
        env.close()
        images.close()
    built_obs = from_pointcloud_obs(obs)
    for c, name in enumerate(obs["sensor_param"]):
        camera, params = rendered["sensor_data"][name], rendered["sensor_param"][name]
        depth = camera["depth"][0, ..., 0].numpy().astype(np.float64)
        hit = depth > 0
        reference = _unprojected(depth, params["intrinsic_cv"][0].numpy().astype(np.float64),
                                 params["extrinsic_cv"][0].numpy().astype(np.float64))
        assert (built_obs.valid[0, c].numpy() == hit).mean() > 0.995 and hit.mean() > 0.5
        both = hit & built_obs.valid[0, c].numpy()
        assert np.abs(built_obs.xyz[0, c].numpy()[both] - reference[both]).max() < 2e-3  # depth's 1 mm steps
        assert torch.equal(built_obs.rgb[0, c], camera["rgb"][0])
        assert torch.equal(built_obs.segmentation[0, c], camera["segmentation"][0, ..., 0].to(built_obs.segmentation.dtype))
    direct, offsets = model.select_action(obs, ["pick up the cube"], torch.Generator().manual_seed(0))
    built, _ = model.select_action(from_pointcloud_obs(obs), ["pick up the cube"], torch.Generator().manual_seed(0))
    assert direct.shape == (1, 4, 8) and torch.equal(direct, built) and offsets.tolist() == [[1, 2, 3, 4]]
    with pytest.raises(ValueError, match="^expected obs_mode='pointcloud' observations"):
        model.select_action({"agent": {}}, ["pick up the cube"])


def test_a_checkpoint_answers_in_its_protocol_and_with_fixed_noise_the_same(tmp_path):
    """In the closed loop a chunk checkpoint answers with its J waypoints at offsets 1 ... J. With
    fixed noise (the default) the same observation gets the same chunk at every query, and another
    episode seed another one; fresh noise gives another chunk at the next query. A protocol, chunk
    length or query spacing other than the checkpoint's is refused in one line."""
    from physmani_ms.eval.policies import make_policy

    config = policy_config("small", **TINY)
    torch.save(dict(config=config.to_dict(), model=ActionPolicy(config).state_dict(), tasks=[ENV_ID]),
               tmp_path / "policy.pt")
    path = str(tmp_path / "policy.pt")
    env = gym.make(ENV_ID, obs_mode="pointcloud", control_mode="pd_joint_pos")
    try:
        obs, _ = env.reset(seed=0)
        task = env.unwrapped
    finally:
        env.close()
    proprio = from_pointcloud_obs(obs).proprio.expand(-1, 3, -1).numpy()

    def answers(noise, seeds):
        policy = make_policy(path, ENV_ID, "chunk", 4, noise=noise)
        out = []
        for seed in seeds:
            policy.reset([seed], ENV_ID)
            out += [policy.query(task, obs, [0], 0, proprio)[0] for _ in range(2)]
        return out

    first, again, other, _ = answers("fixed", [7, 8])
    assert first.offsets.tolist() == [1, 2, 3, 4] and first.poses.shape == (4, 7)
    assert np.array_equal(first.poses, again.poses) and not np.allclose(first.poses, other.poses)
    fresh = answers("fresh", [7])
    assert not np.allclose(fresh[0].poses, fresh[1].poses)
    for args, needle in [(("keypose", 4), "was trained with action 'chunk', not 'keypose'; allowed: --action chunk"),
                         (("chunk", 16), "was trained with horizon 4, not 16; allowed: --horizon 4")]:
        with pytest.raises(ValueError, match=needle):
            make_policy(path, ENV_ID, *args)
    with pytest.raises(ValueError, match="was trained with query_every 10, not 5; allowed: --query-every 10"):
        make_policy(path, ENV_ID, "chunk", 4, query_every=5)
