"""Reproducibility: two world models with one config, fitted and updated on the same frames with
torch on 2 threads, hold bitwise-identical Gaussians after every update. Before the fix they did
not: the backward of indexing with repeated indices (each Gaussian's row of its label's codes,
each point's nearest Gaussian, the rigidity neighbourhoods) is an ``index_put_`` with
accumulation, whose CPU kernel sums in parallel in no fixed order; the field's gradients then
differed at 1e-13, Adam's normalisation made that 1e-8 in its parameters within the first
iteration, and on a Place Cup stream the Gaussians of two runs were 3 cm apart after 5 updates.
Truth: the first model's own Gaussians; the check fails (3 runs in 3) with the rigidity term's
gather by plain indexing, and did not fail with only the point term's or only ``LabelCodes``'
(one run each)."""

import torch

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from synthetic_scene import DT, SYNTHETIC, RigidScene

UPDATES = 5


def run(scene) -> list[torch.Tensor]:
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "canonical.num_gaussians": 1500, "canonical.densify_to": 1800}))
    model.fit_canonical(scene.frame(0.0))
    states = []
    for k in range(1, UPDATES + 1):
        model.update(scene.frame(k * DT), k * DT)
        states.append(model.gaussians.means.detach().clone())
    return states


def test_two_runs_of_one_config_hold_identical_gaussians():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        scene = RigidScene(velocity=(0.3, 0.0, 0.0), yaw_rate=0.5)
        first, second = run(scene), run(scene)
    finally:
        torch.set_num_threads(threads)
    assert [float((a - b).abs().max()) for a, b in zip(first, second)] == [0.0] * UPDATES
