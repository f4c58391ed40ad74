"""The GPU paths, where CUDA exists (skipped elsewhere, saying why): gsplat against the native CPU
rasteriser in outputs and gradients; the world model's compiled integration (CUDA graphs); the
GPU sim with 4 envs, whose fixtures follow their own laws in every env, and whose
``eval --num-envs 4`` records are complete; DDP on NCCL with 2 ranks where 2 GPUs exist."""

import json

import gymnasium as gym
import pytest
import torch

import physmani_ms  # noqa: F401  (registers the tasks)

NO_CUDA = "needs a CUDA device: the GPU paths (gsplat, the GPU sim, NCCL) are tested where one exists"
pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
ENV_ID = "PhysManiDropHoop-v1"


def _scene(seed=0, n=300, width=48, height=40):
    """``n`` Gaussians in front of two cameras. Opacities stay at or below 0.3, so that beyond a
    Gaussian's 3-sigma box its alpha is under gsplat's 1/255 cut (0.3 exp(-4.5) = 0.0033): gsplat,
    which evaluates whole tiles, and the native kernel, which evaluates the box, then composite
    the same pairs."""
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([torch.rand(n, 2, generator=g) * 0.6 - 0.3, 0.8 + 0.6 * torch.rand(n, 1, generator=g)], 1)
    quats = torch.randn(n, 4, generator=g)
    scales = 0.01 + 0.03 * torch.rand(n, 3, generator=g)
    opacities = 0.05 + 0.25 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    view2 = torch.eye(4)
    a = torch.tensor(0.3)
    view2[:3, :3] = torch.tensor([[torch.cos(a), 0, -torch.sin(a)], [0, 1, 0], [torch.sin(a), 0, torch.cos(a)]])
    view2[:3, 3] = torch.tensor([0.15, 0.0, 0.05])
    K = torch.tensor([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]])
    return [means, quats, scales, opacities, colors], torch.stack([torch.eye(4), view2]), torch.stack([K, K]), width, height


def _render_with_grads(params, viewmats, Ks, width, height, backend, device):
    from physmani_ms.world_model.rasterizer import rasterize

    leaves = [p.to(device).requires_grad_(True) for p in params]
    colors, alphas = rasterize(*leaves, viewmats.to(device), Ks.to(device), width, height, render_mode="RGB+ED",
                               backend=backend)
    weights = torch.linspace(0.5, 1.5, colors.numel(), device=device).reshape(colors.shape)
    ((colors * weights).sum() + alphas.sum()).backward()
    return [colors.detach().cpu(), alphas.detach().cpu()], [p.grad.cpu() for p in leaves]


def test_gsplat_matches_the_native_rasteriser_in_outputs_and_gradients():
    scene = _scene()
    gsplat_out, gsplat_grads = _render_with_grads(*scene, backend="gsplat", device="cuda")
    native_out, native_grads = _render_with_grads(*scene, backend="native", device="cpu")
    assert float(native_out[1].max()) > 0.5  # the scene covers the images
    for ours, theirs in zip(native_out, gsplat_out):
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-4)
    for name, ours, theirs in zip(("means", "quats", "scales", "opacities", "colors"), native_grads, gsplat_grads):
        scale = float(theirs.abs().max())
        assert scale > 0, name
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-3 * scale, msg=name)


def test_the_gpu_sim_runs_every_env_on_its_own_law():
    """4 envs in one GPU-sim env: each fixture follows its env's law over 30 held steps, and the
    envs' laws differ (ManiSkill seeds a batched reset once, with its first seed, so env b does
    not draw the law a CPU env reset with seed b draws)."""
    gpu = gym.make(ENV_ID, num_envs=4, sim_backend="physx_cuda", obs_mode="state", render_backend="none")
    try:
        gpu.reset(seed=[0, 1, 2, 3])
        u = gpu.unwrapped
        hold = torch.zeros(gpu.action_space.shape, device=u.device)
        for _ in range(30):
            gpu.step(hold)
            q, law = u.fixture_drive.qpos(), u.motion.state(u.sim_time)[0]
            assert float((q - law).abs().max()) < 3e-3
            offsets, _ = u.fixture_offset_at(u.sim_time)
            assert float(torch.linalg.norm(u.fixture_carrier.pose.p - (u.fixture_center + offsets), dim=-1).max()) < 3e-3
        carriers = u.fixture_carrier.pose.p.cpu()
    finally:
        gpu.close()
    assert float(torch.cdist(carriers, carriers).add(torch.eye(4)).min()) > 1e-3  # four different scenes


def test_eval_with_4_gpu_envs_writes_every_record(tmp_path):
    from physmani_ms.cli import main

    out = tmp_path / "eval.json"
    assert main(["eval", "--env-ids", ENV_ID, "--policy", "random", "--seeds", "0-5", "--num-envs", "4",
                 "--json", str(out)]) == 0
    records = sorted((tmp_path / "eval_episodes" / ENV_ID).glob("seed_*.json"))
    assert [json.loads(p.read_text())["seed"] for p in records] == list(range(6))  # the padded 7th and 8th dropped
    for path in records:
        record = json.loads(path.read_text())
        assert record["env_id"] == ENV_ID and 0 < record["steps"] <= gym.spec(ENV_ID).max_episode_steps
        assert record["decision_steps"] and record["failure"] in ("", "task not solved in time", "planning failure",
                                                                  "late arrival")
    summary = json.loads(out.read_text())
    assert summary["success_rate"][ENV_ID] == pytest.approx(
        sum(json.loads(p.read_text())["success"] for p in records) / 6)


def test_compiled_integration_matches_eager_on_cuda():
    """``compile=True`` on CUDA (``mode="reduce-overhead"``, CUDA graphs): the compiled integration
    carries the Gaussians where the eager one does, through a field far from zero."""
    from physmani_ms.world_model.config import world_model_config
    from physmani_ms.world_model.online import WorldModel
    from physmani_ms.world_model.velocity_field import VelocityField

    torch.manual_seed(0)
    model = WorldModel(world_model_config("small", {"compile": True}), device="cuda")
    model.field = VelocityField().cuda()  # random weights, so that the field is far from zero
    model.canonical_means = torch.randn(300, 3, device="cuda")
    quats = torch.nn.functional.normalize(torch.randn(300, 4, device="cuda"), dim=-1)
    means = torch.randn(300, 3, device="cuda")
    compiled = [model._integrate(means, quats, 0.10, 0.35) for _ in range(3)][-1]  # graphs are recorded, then replayed
    model._advance = model._advance_eager
    eager = model._integrate(means, quats, 0.10, 0.35)
    assert float((eager[0] - means).abs().max()) > 2e-3
    torch.testing.assert_close(compiled[0], eager[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(compiled[1], eager[1], atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs 2 CUDA devices for 2 NCCL ranks")
def test_two_nccl_ranks_train_as_one_process_on_the_union_batch(pickcube_demos, tmp_path_factory, tmp_path):
    from conftest import copy_demos
    from test_policy_ddp import assert_ranks_train_as_one

    assert_ranks_train_as_one(copy_demos(pickcube_demos, tmp_path_factory, "nccl_demos"), tmp_path, cuda=True)
