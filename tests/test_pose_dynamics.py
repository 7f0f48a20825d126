"""Rigid-body pose dynamics: straight-line coasting, the Newton–Euler equations by hand,
the lecture's ad(ζ)ᵀ M ζ form, analytic Jacobians vs autodiff and central differences,
batching, gradient through F w.r.t. log m."""

from __future__ import annotations

import pytest
import torch
from helpers import central_difference, model_from_spec, model_outputs

from torchekf.lie import se3
from torchekf.lie_spaces import SE3Space
from torchekf.models.base import MotionModel
from torchekf.models.pose_dynamics import RigidBodyDynamics

DT = 0.05
J_DIAG = (0.2, 0.3, 0.5)


def full_inertia() -> torch.Tensor:
    return torch.tensor([[0.3, 0.04, -0.02], [0.04, 0.4, 0.01], [-0.02, 0.01, 0.6]])


def random_state(batch, gen) -> torch.Tensor:
    T = SE3Space.from_matrix(se3.exp(torch.randn(*batch, 6, generator=gen)))
    return torch.cat((T, 1.5 * torch.randn(*batch, 6, generator=gen)), -1)


def test_coasting_straight_line():
    """No wrench, ω = 0: ζ stays, p moves by τ R v per step on a straight line."""
    model = RigidBodyDynamics(mass=2.0, inertia=full_inertia())
    R = se3.rotation(se3.exp(torch.tensor([0.0, 0.0, 0.0, 0.3, -0.4, 0.5])))
    p0 = torch.tensor([1.0, 2.0, 3.0])
    v = torch.tensor([0.7, -0.2, 0.4])
    x = torch.cat((SE3Space.from_rotation_translation(R, p0), v, torch.zeros(3)))
    steps = 30
    for _ in range(steps):
        x = model(x, torch.zeros(6), DT)
    torch.testing.assert_close(x[12:], torch.cat((v, torch.zeros(3))), atol=1e-14, rtol=0)
    torch.testing.assert_close(SE3Space.rotation(x[:12]), R, atol=1e-14, rtol=0)
    torch.testing.assert_close(SE3Space.translation(x[:12]), p0 + steps * DT * R @ v)


def test_newton_euler_by_hand():
    """m(v̇ + ω × v) = f and J ω̇ + ω × Jω = τ on a hand case (J = diag(1, 2, 3), m = 2)."""
    model = RigidBodyDynamics(mass=2.0, inertia=(1.0, 2.0, 3.0))
    v, w = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 2.0])
    f, tau = torch.tensor([0.0, 1.0, 0.0]), torch.tensor([1.0, 0.0, 0.0])
    acc = model.acceleration(torch.cat((v, w)), torch.cat((f, tau)))
    # ω × v = (0, 2, 0): v̇ = f/m − ω × v = (0, 0.5, 0) − (0, 2, 0)
    torch.testing.assert_close(acc[:3], torch.tensor([0.0, -1.5, 0.0]))
    # Jω = (0, 0, 6), ω × Jω = 0: ω̇ = J⁻¹ τ = (1, 0, 0)
    torch.testing.assert_close(acc[3:], torch.tensor([1.0, 0.0, 0.0]))
    w2 = torch.tensor([1.0, 1.0, 0.0])  # Jω = (1, 2, 0), ω × Jω = (0, 0, 1)
    acc2 = model.acceleration(torch.cat((v, w2)), torch.zeros(6))
    torch.testing.assert_close(acc2[3:], torch.tensor([0.0, 0.0, -1.0 / 3.0]))
    torch.testing.assert_close(acc2[:3], -torch.linalg.cross(w2, v))


def test_matches_newton_euler_random():
    gen = torch.Generator().manual_seed(0)
    m, J = 1.7, full_inertia()
    model = RigidBodyDynamics(mass=m, inertia=J)
    zeta, wrench = torch.randn(5, 6, generator=gen), torch.randn(5, 6, generator=gen)
    acc = model.acceleration(zeta, wrench)
    v, w = zeta[:, :3], zeta[:, 3:]
    torch.testing.assert_close(m * (acc[:, :3] + torch.linalg.cross(w, v)), wrench[:, :3])
    Jw = w @ J.mT
    torch.testing.assert_close(acc[:, 3:] @ J.mT + torch.linalg.cross(w, Jw), wrench[:, 3:])
    # the lecture's form M ζ̇ = ad(ζ)ᵀ M ζ + w
    M = model.generalized_mass()
    lhs = acc @ M.mT
    rhs = (se3.curly_hat(zeta).mT @ (zeta @ M.mT)[..., None])[..., 0] + wrench
    torch.testing.assert_close(lhs, rhs)


def test_pose_step_is_exponential():
    gen = torch.Generator().manual_seed(1)
    model = RigidBodyDynamics()
    x = random_state((), gen)
    y = model(x, torch.randn(6, generator=gen), DT)
    expect = SE3Space.to_matrix(x[:12]) @ se3.exp(DT * x[12:])
    torch.testing.assert_close(SE3Space.to_matrix(y[:12]), expect)


@pytest.mark.parametrize("inertia", ["diag", "full"])
def test_jacobian_matches_autodiff_and_fd(inertia):
    gen = torch.Generator().manual_seed(2)
    model = RigidBodyDynamics(mass=1.3, inertia=J_DIAG if inertia == "diag" else full_inertia())
    space = model.state_space
    x, u = random_state((4,), gen), torch.randn(4, 6, generator=gen)
    y, F = model.jacobian(x, u, DT)
    y_ad, F_ad = MotionModel.jacobian(model, x, u, DT)
    torch.testing.assert_close(y, y_ad, atol=1e-12, rtol=0)
    torch.testing.assert_close(F, F_ad, atol=1e-10, rtol=0)
    zero = torch.zeros(4, space.tangent_dim)
    F_fd = central_difference(lambda d: space.local(y, model(space.retract(x, d), u, DT)), zero)
    torch.testing.assert_close(F, F_fd, atol=1e-7, rtol=0)
    G_fd = central_difference(lambda c: space.local(y, model(x, c, DT)), u)
    torch.testing.assert_close(model.control_jacobian(x, u, DT), G_fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batched_equals_loop(batch):
    gen = torch.Generator().manual_seed(3)
    model = RigidBodyDynamics(inertia=full_inertia())
    x, u = random_state(batch, gen), torch.randn(*batch, 6, generator=gen)
    y, F = model.jacobian(x, u, DT)
    assert y.shape == (*batch, 18) and F.shape == (*batch, 12, 12)
    xf, uf = x.reshape(-1, 18), u.reshape(-1, 6)
    for i in range(xf.shape[0]):
        yi, Fi = model.jacobian(xf[i], uf[i], DT)
        torch.testing.assert_close(y.reshape(-1, 18)[i], yi, atol=1e-14, rtol=0)
        torch.testing.assert_close(F.reshape(-1, 12, 12)[i], Fi, atol=1e-14, rtol=0)


def test_gradcheck_log_mass_and_inertia():
    gen = torch.Generator().manual_seed(4)
    model = RigidBodyDynamics(mass=1.2, inertia=J_DIAG, learn_mass=True, learn_inertia=True)
    x, u = random_state((2,), gen), torch.randn(2, 6, generator=gen)

    def fn(log_m, log_j):
        params = {"log_mass": log_m, "log_inertia": log_j}
        return torch.func.functional_call(model, params, (x, u, DT))

    lm = model.log_mass.detach().clone().requires_grad_(True)
    lj = model.log_inertia.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (lm, lj))


def test_validation_and_spec():
    model = RigidBodyDynamics(mass=2.5, inertia=J_DIAG)
    with pytest.raises(ValueError):
        model(torch.zeros(18), torch.zeros(4), DT)
    spec = model.spec()
    assert spec["class"] == "RigidBodyDynamics"
    gen = torch.Generator().manual_seed(12)
    x, u = random_state((3,), gen), torch.randn(3, 6, generator=gen)
    for m in (model, RigidBodyDynamics(mass=0.7, inertia=full_inertia(), learn_mass=True)):
        torch.testing.assert_close(
            model_outputs(model_from_spec(m.spec()), x, u, DT),
            model_outputs(m, x, u, DT),
            rtol=1e-14,
            atol=1e-14,
        )
