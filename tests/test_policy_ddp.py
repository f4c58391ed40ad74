"""Data-parallel training: steps on 2 gloo ranks under ``torchrun`` give the weights of one
process on the union batch (DDP averages the ranks' gradients of their halves). The same on 2
NCCL ranks is in ``test_gpu.py``."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import copy_demos
from physmani_ms.policy.checkpoint import load_checkpoint

ENV_ID = "PhysManiPickCube-v1"
SCRIPT = Path(__file__).with_name("ddp_train.py")


@pytest.fixture(scope="module")
def dataset(pickcube_demos, tmp_path_factory):
    return copy_demos(pickcube_demos, tmp_path_factory, "ddp_demos")


def _run(dataset, run, steps, batch, ranks, cuda):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"] \
        if ranks > 1 else [sys.executable]
    env = dict(os.environ, OMP_NUM_THREADS="1", **({} if cuda else {"CUDA_VISIBLE_DEVICES": ""}))
    subprocess.run([*launcher, str(SCRIPT), str(dataset), ENV_ID, str(run), str(steps), str(batch)],
                   check=True, env=env, capture_output=True, timeout=600)
    return load_checkpoint(run / "last.pt")


def test_two_gloo_ranks_train_as_one_process_on_the_union_batch(dataset, tmp_path):
    assert_ranks_train_as_one(dataset, tmp_path, cuda=False)


def assert_ranks_train_as_one(dataset, tmp_path, cuda: bool):
    """2 ranks (NCCL on 2 GPUs with ``cuda``, else gloo on the CPU) against one process on the
    union batch and one on a rank's half batch."""
    one = _run(dataset, tmp_path / "one", 2, 4, 1, cuda)
    two = _run(dataset, tmp_path / "two", 2, 4, 2, cuda)
    half = _run(dataset, tmp_path / "half", 2, 2, 1, cuda)  # what a rank alone, on its half, would do
    assert one["model"].keys() == two["model"].keys()
    differs = 0
    for name, weight in one["model"].items():
        # Attention without RoPE is invariant to its key bias (softmax's shift), so that gradient
        # is rounding noise, which Adam's first steps scale to +-lr each: bound it by that.
        zero_gradient = name.endswith("k.bias") and name.split(".")[0] in ("scene_language", "trajectory_language")
        atol = 2 * 1e-4 * 2 if zero_gradient else 1e-6
        torch.testing.assert_close(two["model"][name], weight, rtol=1e-5, atol=atol, msg=name)
        differs += not torch.allclose(half["model"][name], weight, rtol=1e-5, atol=1e-6)
    assert differs > 0.5 * len(one["model"])  # the weights do depend on which rows were trained on
    assert [e["step"] for e in two["log"]["train"]] == [1, 2]
    for a, b in zip(one["log"]["train"], two["log"]["train"]):
        assert abs(a["loss"] - b["loss"]) < 1e-4 * abs(a["loss"])
