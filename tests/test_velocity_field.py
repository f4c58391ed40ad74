"""The divergence-free velocity field and its integrator against closed forms."""

import math

import torch
from scipy.spatial.transform import Rotation

from physmani_ms.world_model.integrator import integrate
from physmani_ms.world_model.velocity_field import (
    VelocityField,
    positional_encoding,
    velocity,
    velocity_jacobian,
)


def test_encodings_have_the_papers_sizes():
    assert positional_encoding(torch.zeros(5, 3), 8).shape == (5, 51)
    assert positional_encoding(torch.zeros(1, 1), 3).shape == (1, 7)


def test_divergence_is_zero_by_autograd():
    torch.manual_seed(0)
    components = torch.randn(64, 6, dtype=torch.float64)
    g = torch.randn(64, 3, dtype=torch.float64, requires_grad=True)
    v = velocity(components, g)
    div = sum(torch.autograd.grad(v[:, i].sum(), g, create_graph=True)[0][:, i] for i in range(3))
    assert div.abs().max() < 1e-12


def test_closed_form_jacobian_matches_autograd():
    torch.manual_seed(1)
    components = torch.randn(16, 6, dtype=torch.float64)
    g = torch.randn(16, 3, dtype=torch.float64)
    auto = torch.stack([torch.autograd.functional.jacobian(lambda x: velocity(components[i:i + 1], x[None])[0], g[i])
                        for i in range(16)])
    torch.testing.assert_close(velocity_jacobian(components), auto)


def paper_basis(g: torch.Tensor) -> torch.Tensor:
    """The paper's B(g) [N, 6, 3], row by row: three translations, then rotations about z, y, x."""
    x, y, z = g.unbind(-1)
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    rows = [(one, zero, zero), (zero, one, zero), (zero, zero, one), (-y, x, zero), (z, zero, -x), (zero, -z, y)]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def test_velocity_is_the_papers_basis_expansion():
    torch.manual_seed(3)
    components, g = torch.randn(40, 6, dtype=torch.float64), torch.randn(40, 3, dtype=torch.float64)
    torch.testing.assert_close(velocity(components, g), torch.einsum("nk,nkd->nd", components, paper_basis(g)))


def test_basis_represents_rigid_motion_exactly():
    """v = u + w x g for any translation u and rotation w is V = [u, w_z, w_y, w_x]."""
    torch.manual_seed(2)
    u, w = torch.randn(3, dtype=torch.float64), torch.randn(3, dtype=torch.float64)
    g = torch.randn(50, 3, dtype=torch.float64)
    components = torch.cat([u, w[[2, 1, 0]]]).expand(50, 6)
    expected = u + torch.stack([w[1] * g[:, 2] - w[2] * g[:, 1], w[2] * g[:, 0] - w[0] * g[:, 2],
                                w[0] * g[:, 1] - w[1] * g[:, 0]], dim=-1)
    torch.testing.assert_close(velocity(components, g), expected)


def test_network_shapes_static_slot_and_gradients():
    field = VelocityField()
    g0 = torch.rand(32, 3)
    V = field(g0, 0.25)
    assert V.shape == (32, 6)
    assert torch.allclose(field.weights(0.25)[-1], torch.zeros(6))  # the static slot
    codes = field.codes(g0)
    assert torch.allclose(codes.sum(-1), torch.ones(32)) and (codes >= 0).all()
    V.square().sum().backward()
    assert all(p.grad is not None for p in field.parameters())


def _rigid_rotation(omega_z: float, center: torch.Tensor):
    """A constant rotation about the vertical axis through ``center``: v = w x (g - c)."""
    w = torch.tensor([0.0, 0.0, omega_z], dtype=torch.float64)
    u = -torch.linalg.cross(w, center)  # so that v = u + w x g = w x (g - c)
    components = torch.cat([u, w[[2, 1, 0]]])[None]
    return lambda t, n=1: components.expand(n, 6)


def test_integrating_a_rigid_rotation_matches_the_closed_form_to_second_order():
    omega, center = 1.3, torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64)
    torch.manual_seed(3)
    g0 = torch.randn(20, 3, dtype=torch.float64) * 0.3
    q0 = torch.nn.functional.normalize(torch.randn(20, 4, dtype=torch.float64), dim=-1)
    field = _rigid_rotation(omega, center)
    comps = lambda t: field(t, 20)  # noqa: E731
    a = omega * 1.0
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
    g_true = (g0 - center) @ Rz.T + center
    # the reference rotation from scipy (quaternions there are xyzw), not the integrator's helpers
    as_matrix = lambda q: torch.from_numpy(Rotation.from_quat(q.roll(-1, dims=-1).numpy()).as_matrix())  # noqa: E731
    R_true = Rz @ as_matrix(q0)  # the body turned by the world-frame rotation about z
    errors = []
    for steps in (10, 20, 40):
        g, q = integrate(comps, g0, q0, 0.0, 1.0, steps)
        errors.append(float((g - g_true).norm(dim=-1).max()))
        torch.testing.assert_close(as_matrix(q), R_true, atol=1e-10, rtol=0)  # exact for constant w
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(1.8 < p < 2.3 for p in orders), (errors, orders)
    assert errors[-1] < 1e-3


def test_one_call_for_many_times_gives_each_times_components_and_integration():
    """f_vel's time MLP evaluated once for all of an integration's times (the update's path) gives
    what one call per time gives (the reference), and so does the integration through them."""
    torch.manual_seed(1)
    field = VelocityField().double()
    g0 = torch.rand(40, 3, dtype=torch.float64)
    codes = field.codes(g0)
    times = torch.tensor([0.1, 0.125, 0.15, 0.175], dtype=torch.float64)  # two RK2 steps from 0.1 to 0.2
    batched = field.from_codes(codes, times)
    assert batched.shape == (4, 40, 6)
    for k, t in enumerate(times.tolist()):
        torch.testing.assert_close(batched[k], codes @ field.weights(t), rtol=1e-12, atol=1e-12)
    q0 = torch.nn.functional.normalize(torch.randn(40, 4, dtype=torch.float64), dim=-1)
    one_by_one = integrate(lambda t: codes @ field.weights(float(t)), g0, q0, 0.1, 0.2, 2)
    for got, want in zip(integrate(batched, g0, q0, 0.1, 0.2, 2), one_by_one):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
