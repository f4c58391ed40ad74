"""The DDPM head (3D Diffuser Actor's) against closed forms: its noise schedules against the
cosine schedule's telescoped alpha_bar and the product of the scaled-linear betas, and its
sampler, fed the exact noise of a known x_0, against the Gaussian posterior q(x_{k-1} | x_k, x_0)
written in its Bayes (product-of-Gaussians) form, not diffusers' coefficient form."""

import math

import numpy as np
import pytest
import torch

from physmani_ms.policy.config import policy_config
from physmani_ms.policy.heads import DDPM

T = 100


def _reference_alpha_bar() -> np.ndarray:
    """[T, 9] alpha_bar_k: scaled-linear betas (sqrt spaced from 1e-2 to sqrt(0.02)) for xyz, the
    cosine schedule's alpha_bar((k + 1) / T) / alpha_bar(0) for the 6D rotation."""
    root = np.sqrt(1e-4) + np.arange(T) * (np.sqrt(0.02) - np.sqrt(1e-4)) / (T - 1)
    position = np.cumprod(1 - root ** 2)
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    rotation = np.array([f((k + 1) / T) / f(0) for k in range(T)])
    return np.concatenate([np.repeat(position[:, None], 3, 1), np.repeat(rotation[:, None], 6, 1)], axis=1)


def test_the_schedules_are_the_closed_forms():
    head = DDPM(T)
    reference = _reference_alpha_bar()
    # the cosine schedule's last beta is capped at 0.999, so its telescoped form holds before it
    np.testing.assert_allclose(head.alphas_cumprod[:-1].numpy(), reference[:-1], rtol=2e-5)
    np.testing.assert_allclose(head.alphas_cumprod[-1, :3].numpy(), reference[-1, :3], rtol=2e-5)
    assert abs(float(head.betas[-1, 3]) - 0.999) < 1e-6


def test_the_sampler_draws_the_posterior_of_the_exact_noise():
    """Fed eps = (x_k - sqrt(abar_k) x_0) / sqrt(1 - abar_k), each step draws x_{k-1} from
    N(mean, 1 / precision) with precision = 1 / (1 - abar_{k-1}) + alpha_k / beta_k and
    mean = (sqrt(abar_{k-1}) x_0 / (1 - abar_{k-1}) + sqrt(alpha_k) x_k / beta_k) / precision;
    the last step returns x_0."""
    head = DDPM(T)
    abar = _reference_alpha_bar()
    rows = 20_000
    x0 = torch.tensor([0.3, -0.7, 0.1, 0.9, -0.2, 0.0, 0.4, 0.5, -0.6])
    seen = {}

    def exact(x_t, time):
        k = int(round(float(time[0]) * 1000))
        seen[k] = x_t.double().numpy()
        a = torch.as_tensor(abar[k], dtype=torch.float32)
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()

    out = head.sample(exact, (rows, 9), "cpu", torch.Generator().manual_seed(0))
    assert sorted(seen) == list(range(T))
    np.testing.assert_allclose(out.numpy(), np.broadcast_to(x0.numpy(), out.shape), atol=1e-5)
    for k in (90, 50, 10, 2):
        a_prev, alpha = abar[k - 1], abar[k] / abar[k - 1]
        beta = 1 - alpha
        precision = 1 / (1 - a_prev) + alpha / beta
        mean = (np.sqrt(a_prev) * x0.numpy() / (1 - a_prev) + np.sqrt(alpha) * seen[k] / beta) / precision
        residual = seen[k - 1] - mean  # [rows, 9]
        assert np.all(np.abs(residual.mean(0)) < 4 * np.sqrt(1 / precision / rows) + 1e-6), k
        np.testing.assert_allclose(residual.var(0) * precision, 1, rtol=0.05)


def test_an_unknown_head_is_one_line():
    with pytest.raises(ValueError, match="invalid head 'diffusion'; allowed: flow, ddpm"):
        policy_config("small", head="diffusion")
