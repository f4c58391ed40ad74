"""The history term (``velocity_window``): fitted to the model's own committed states of the last
frames alone, f_vel's slot velocities take on their motion. The states are the canonical
Gaussians with the block's moved at a constant velocity, and the block's code is pinned to one
dynamic slot (the table's to the static slot), so that the term alone decides that slot's
velocity; the reference is the closed-form velocity."""

import pytest
import torch

from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.forecast import Forecast
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model.velocity_field import velocity
from synthetic_scene import TARGET_ID, RigidScene

DT = 0.05
SYNTHETIC = {"image_size": None, "canonical.num_gaussians": 500, "canonical.densify_to": 550, "canonical.iters": 20, "canonical.densify_at": 10}


@pytest.mark.parametrize("window", [2, 5])
def test_history_term_fits_f_vel_to_the_recent_track(window):
    torch.manual_seed(0)
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "update.velocity_window": window}))
    model.fit_canonical(RigidScene().frame(0.0))
    g, codes = model.gaussians, model.label_codes
    block = g.labels == TARGET_ID
    with torch.no_grad():  # the block on dynamic slot 0, the table on the static (last) slot
        codes.logits[codes.index[block][0], 0] = 30.0
        codes.logits[codes.index[~block][0], -1] = 30.0
    v = torch.tensor([0.2, -0.1, 0.05])  # m/s
    start = g.means.detach()
    model.history = [Forecast(k * DT, torch.where(block[:, None], start + v * k * DT, start), g.quats.detach())
                     for k in range(window + 1)]
    model.time = window * DT
    with torch.no_grad():
        g.means.copy_(model.history[-1].means)
    optimizer = torch.optim.Adam(model.field.weight_mlp.parameters(), lr=3e-3)
    for it in range(300):
        loss = model._history_loss(model.codes())
        first = float(loss.detach()) if it == 0 else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(loss.detach()) < 0.05 * first, (float(loss.detach()), first)
    means, V = model.velocity_components()
    torch.testing.assert_close(velocity(V[block], means[block]).mean(0), v, atol=0.01, rtol=0.0)
    assert float(velocity(V[~block], means[~block]).norm(dim=-1).max()) < 1e-3


def test_the_history_term_on_a_subset_is_the_full_terms_mean_over_its_rows():
    """``update.history_gaussians``: each Gaussian's track through f_vel depends on its own code and
    position alone, so the term over a fixed random subset of 100 Gaussians is the mean, over those
    rows, of every Gaussian's distance when all are carried (computed here from the full track)."""
    torch.manual_seed(0)
    model = WorldModel(world_model_config("small", {**SYNTHETIC, "update.history_gaussians": 100}))
    model.fit_canonical(RigidScene().frame(0.0))
    g = model.gaussians
    rows = model.history_rows
    assert len(rows) == 100 == len(rows.unique()) and bool((rows[1:] > rows[:-1]).all())
    start = g.means.detach()
    model.history = [Forecast(k * DT, start + torch.tensor([0.01, 0.0, 0.0]) * k, g.quats.detach()) for k in range(4)]
    codes = model.codes().detach()
    subset = float(model._history_loss(codes))
    means, quats, per_gaussian = start, g.quats.detach(), []
    for before, after in zip(model.history, model.history[1:]):
        means, quats = model._integrate(means, quats, before.time, after.time, codes)
        per_gaussian.append(torch.linalg.norm(means - after.means, dim=-1))
    full = torch.stack(per_gaussian).mean(0)  # [N], mean over the 3 intervals
    assert subset == pytest.approx(float(full[rows].mean()), rel=1e-5)
