"""Quadrotor dynamics: hover equilibrium, exact free fall, torque-free principal-axis spin,
analytic Jacobians vs the generic autodiff path and central differences, batching,
gradcheck w.r.t. log m and log diag J."""

from __future__ import annotations

import pytest
import torch
from helpers import central_difference, model_from_spec, model_outputs

from torchekf.lie import so3
from torchekf.models.base import MotionModel
from torchekf.models.quadrotor import QuadrotorDynamics

DT = 0.05
J_DIAG = (0.02, 0.03, 0.05)


def random_state(batch, gen) -> torch.Tensor:
    p = torch.randn(*batch, 3, generator=gen)
    R = so3.exp(1.2 * torch.randn(*batch, 3, generator=gen))
    v = torch.randn(*batch, 3, generator=gen)
    w = 2.0 * torch.randn(*batch, 3, generator=gen)
    return torch.cat((p, R.reshape(*batch, 9), v, w), -1)


def random_control(batch, gen) -> torch.Tensor:
    rho = 5.0 + 10.0 * torch.rand(*batch, 1, generator=gen)
    return torch.cat((rho, 0.1 * torch.randn(*batch, 3, generator=gen)), -1)


def full_inertia() -> torch.Tensor:
    A = torch.tensor([[0.03, 0.004, -0.002], [0.004, 0.04, 0.001], [-0.002, 0.001, 0.06]])
    return A


def level_at(p, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)) -> torch.Tensor:
    return torch.cat(
        (torch.tensor(p), torch.eye(3).reshape(9), torch.tensor(v), torch.tensor(w)), -1
    )


def generic_jacobian(model, x, u, dt):
    return MotionModel.jacobian(model, x, u, dt)


def test_hover_is_equilibrium():
    model = QuadrotorDynamics(mass=1.3, inertia=J_DIAG)
    x = level_at([1.0, -2.0, 3.0])
    u = torch.cat((model.hover_thrust().reshape(1), torch.zeros(3)))
    y = x
    for _ in range(50):
        y = model(y, u, DT)
    torch.testing.assert_close(y, x, atol=1e-12, rtol=0.0)


def test_free_fall_exact():
    model = QuadrotorDynamics(mass=0.8, gravity=9.81)
    x = level_at([0.0, 0.0, 10.0])
    u = torch.zeros(4)
    steps = 40
    for _ in range(steps):
        x = model(x, u, DT)
    t = steps * DT
    torch.testing.assert_close(x[2], torch.tensor(10.0 - 9.81 * t * t / 2), atol=1e-12, rtol=0)
    torch.testing.assert_close(x[14], torch.tensor(-9.81 * t), atol=1e-12, rtol=0)
    torch.testing.assert_close(x[:2], torch.zeros(2), atol=0, rtol=0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_free_principal_spin(axis):
    model = QuadrotorDynamics(inertia=J_DIAG)
    w = [0.0, 0.0, 0.0]
    w[axis] = 3.0
    x = level_at([0.0, 0.0, 0.0], w=w)
    u = torch.zeros(4)
    y = x
    steps = 20
    for _ in range(steps):
        y = model(y, u, DT)
    torch.testing.assert_close(y[15:], torch.tensor(w), atol=1e-12, rtol=0)
    R = y[3:12].reshape(3, 3)
    torch.testing.assert_close(R, so3.exp(steps * DT * torch.tensor(w)), atol=1e-12, rtol=0)


def test_rotated_thrust_direction():
    """v̇ = −g e₃ + (ρ/m) R e₃: tilted 90° about x, the thrust points along −y."""
    model = QuadrotorDynamics(mass=2.0)
    R = so3.exp(torch.tensor([torch.pi / 2, 0.0, 0.0]))
    x = torch.cat((torch.zeros(3), R.reshape(9), torch.zeros(6)))
    y = model(x, torch.tensor([4.0, 0.0, 0.0, 0.0]), DT)
    torch.testing.assert_close(y[12:15], DT * torch.tensor([0.0, -2.0, -9.81]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("inertia", ["diag", "full"])
def test_jacobian_matches_autodiff_and_fd(inertia):
    gen = torch.Generator().manual_seed(0)
    J = J_DIAG if inertia == "diag" else full_inertia()
    model = QuadrotorDynamics(mass=1.1, inertia=J)
    space = model.state_space
    x, u = random_state((4,), gen), random_control((4,), gen)
    y, F = model.jacobian(x, u, DT)
    y_ad, F_ad = generic_jacobian(model, x, u, DT)
    torch.testing.assert_close(y, y_ad, atol=1e-12, rtol=0)
    torch.testing.assert_close(F, F_ad, atol=1e-10, rtol=0)
    zero = torch.zeros(4, space.tangent_dim)
    F_fd = central_difference(lambda d: space.local(y, model(space.retract(x, d), u, DT)), zero)
    torch.testing.assert_close(F_ad, F_fd, atol=1e-7, rtol=0)


def test_control_jacobian_fd():
    gen = torch.Generator().manual_seed(1)
    model = QuadrotorDynamics(mass=1.1, inertia=full_inertia())
    space = model.state_space
    x, u = random_state((3,), gen), random_control((3,), gen)
    y = model(x, u, DT)
    G_fd = central_difference(lambda c: space.local(y, model(x, c, DT)), u)
    torch.testing.assert_close(model.control_jacobian(x, u, DT), G_fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batched_equals_loop(batch):
    gen = torch.Generator().manual_seed(2)
    model = QuadrotorDynamics(inertia=full_inertia())
    x, u = random_state(batch, gen), random_control(batch, gen)
    y, F = model.jacobian(x, u, DT)
    assert y.shape == (*batch, 18) and F.shape == (*batch, 12, 12)
    xf, uf = x.reshape(-1, 18), u.reshape(-1, 4)
    for i in range(xf.shape[0]):
        yi, Fi = model.jacobian(xf[i], uf[i], DT)
        torch.testing.assert_close(y.reshape(-1, 18)[i], yi, atol=1e-14, rtol=0)
        torch.testing.assert_close(F.reshape(-1, 12, 12)[i], Fi, atol=1e-14, rtol=0)


@pytest.mark.parametrize("acceleration_state", [False, True])
def test_gradcheck_log_mass_and_inertia(acceleration_state):
    gen = torch.Generator().manual_seed(3)
    model = QuadrotorDynamics(
        mass=1.2,
        inertia=J_DIAG,
        learn_mass=True,
        learn_inertia=True,
        acceleration_state=acceleration_state,
    )
    assert {n for n, _ in model.named_parameters()} == {"log_mass", "log_inertia"}
    x, u = random_state((2,), gen), random_control((2,), gen)
    if acceleration_state:
        x = with_acceleration(x, gen)

    def fn(log_m, log_j):
        params = {"log_mass": log_m, "log_inertia": log_j}
        return torch.func.functional_call(model, params, (x, u, DT))

    lm = model.log_mass.detach().clone().requires_grad_(True)
    lj = model.log_inertia.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (lm, lj))


def test_jacobian_gradient_wrt_log_mass():
    """d(sum W ⊙ F)/d log m by autograd == central differences (F stays in the graph)."""
    gen = torch.Generator().manual_seed(4)
    model = QuadrotorDynamics(mass=1.2, learn_mass=True)
    x, u = random_state((2,), gen), random_control((2,), gen)
    W = torch.randn(2, 12, 12, generator=gen)
    loss = (W * model.jacobian(x, u, DT)[1]).sum()
    (grad,) = torch.autograd.grad(loss, model.log_mass)
    eps, vals = 1e-6, []
    with torch.no_grad():
        base = model.log_mass.clone()
        for s in (1.0, -1.0):
            model.log_mass.copy_(base + s * eps)
            vals.append((W * model.jacobian(x, u, DT)[1]).sum())
        model.log_mass.copy_(base)
    torch.testing.assert_close(grad, (vals[0] - vals[1]) / (2 * eps), atol=1e-7, rtol=1e-6)


def test_validation_and_spec():
    with pytest.raises(ValueError):
        QuadrotorDynamics(mass=-1.0)
    with pytest.raises(ValueError):
        QuadrotorDynamics(inertia=full_inertia(), learn_inertia=True)
    model = QuadrotorDynamics(mass=1.5, inertia=J_DIAG, gravity=9.7, learn_inertia=True)
    with pytest.raises(ValueError):
        model(torch.zeros(17), torch.zeros(4), DT)
    spec = model.spec()
    assert spec["class"] == "QuadrotorDynamics" and spec["mass"] == pytest.approx(1.5)
    gen = torch.Generator().manual_seed(9)
    x, u = random_state((3,), gen), random_control((3,), gen)
    torch.testing.assert_close(
        model_outputs(model_from_spec(spec), x, u, DT),
        model_outputs(model, x, u, DT),
        rtol=1e-14,
        atol=1e-14,
    )
    full = QuadrotorDynamics(mass=0.8, inertia=full_inertia(), learn_mass=True)
    torch.testing.assert_close(
        model_outputs(model_from_spec(full.spec()), x, u, DT),
        model_outputs(full, x, u, DT),
        rtol=1e-14,
        atol=1e-14,
    )


# --- acceleration state ------------------------------------------------------------------


def with_acceleration(x, gen) -> torch.Tensor:
    return torch.cat((x, torch.randn(*x.shape[:-1], 3, generator=gen)), -1)


@pytest.mark.parametrize("inertia", ["diag", "full"])
def test_acceleration_state_jacobians_match_autodiff_and_fd(inertia):
    gen = torch.Generator().manual_seed(5)
    J = J_DIAG if inertia == "diag" else full_inertia()
    model = QuadrotorDynamics(mass=1.1, inertia=J, acceleration_state=True)
    space = model.state_space
    assert space.dim == 21 and space.tangent_dim == 15 and len(model.tangent_names) == 15
    x = with_acceleration(random_state((4,), gen), gen)
    u = random_control((4,), gen)
    y, F = model.jacobian(x, u, DT)
    y_ad, F_ad = generic_jacobian(model, x, u, DT)
    torch.testing.assert_close(y, y_ad, atol=1e-12, rtol=0)
    torch.testing.assert_close(F, F_ad, atol=1e-10, rtol=0)
    zero = torch.zeros(4, space.tangent_dim)
    F_fd = central_difference(lambda d: space.local(y, model(space.retract(x, d), u, DT)), zero)
    torch.testing.assert_close(F_ad, F_fd, atol=1e-7, rtol=0)
    assert (F[..., :, 12:] == 0).all()  # a⁺ does not depend on a
    G_fd = central_difference(lambda c: space.local(y, model(x, c, DT)), u)
    torch.testing.assert_close(model.control_jacobian(x, u, DT), G_fd, atol=1e-8, rtol=0)


def test_acceleration_state_is_the_end_of_step_acceleration_and_the_rest_is_unchanged():
    """a⁺ = −g e₃ + (ρ/m) R⁺ e₃, and p, R, v, ω evolve exactly as without the extra state;
    its specific force R⁺ᵀ(a⁺ + g e₃) is the thrust's (ρ/m) e₃ in any attitude."""
    gen = torch.Generator().manual_seed(6)
    plain = QuadrotorDynamics(mass=1.3, inertia=J_DIAG)
    model = QuadrotorDynamics(mass=1.3, inertia=J_DIAG, acceleration_state=True)
    x = random_state((5,), gen)
    u = random_control((5,), gen)
    y = model(with_acceleration(x, gen), u, DT)
    torch.testing.assert_close(y[..., :18], plain(x, u, DT), atol=0, rtol=0)
    R_next = y[..., 3:12].reshape(5, 3, 3)
    g_up = torch.tensor([0.0, 0.0, 9.81])
    specific = (R_next.mT @ (y[..., 18:] + g_up)[..., None])[..., 0]
    expected = torch.zeros(5, 3)
    expected[:, 2] = u[:, 0] / 1.3
    torch.testing.assert_close(specific, expected, atol=1e-12, rtol=0)
    # The step with the acceleration read back from the state: v⁺ − v = τ a for a level
    # hover-free start with ω = 0 (R⁺ = R).
    level = torch.cat((level_at([0.0, 0.0, 0.0]), torch.zeros(3)))
    out = model(level, torch.tensor([20.0, 0.0, 0.0, 0.0]), DT)
    torch.testing.assert_close(out[12:15], DT * out[18:21], atol=1e-14, rtol=0)
    spec = model.spec()
    assert spec["acceleration_state"] is True
    xa = with_acceleration(x, gen)
    torch.testing.assert_close(
        model_outputs(model_from_spec(spec), xa, u, DT),
        model_outputs(model, xa, u, DT),
        rtol=1e-14,
        atol=1e-14,
    )
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 21\)"):
        model(x, u, DT)
