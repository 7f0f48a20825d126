"""Differential drive and Ackermann: hand-computed values, Jacobians vs autodiff and
central finite differences, batching, limits (ω → 0), gradcheck of learnable geometry."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import central_difference
from torch.func import jacfwd, vmap

from torchekf.models import Ackermann, DifferentialDrive


def test_exact_quarter_circle_by_hand():
    """v = 1, ω = π/2, τ = 1 from the origin: radius 2/π, end (2/π, 2/π, π/2)."""
    dd = DifferentialDrive("exact")
    out = dd(torch.zeros(3), torch.tensor([1.0, math.pi / 2]), 1.0)
    torch.testing.assert_close(out, torch.tensor([2 / math.pi, 2 / math.pi, math.pi / 2]))


def test_euler_step_by_hand():
    dd = DifferentialDrive("euler")
    out = dd(torch.tensor([1.0, 2.0, math.pi / 3]), torch.tensor([2.0, 0.5]), 0.1)
    expected = torch.tensor([1.0 + 0.2 * 0.5, 2.0 + 0.2 * math.sqrt(3) / 2, math.pi / 3 + 0.05])
    torch.testing.assert_close(out, expected)


def test_exact_equals_euler_at_zero_turn_rate_and_euler_limit_for_small_steps():
    x = torch.tensor([0.3, -0.2, 2.0])
    u = torch.tensor([1.5, 0.0])
    torch.testing.assert_close(
        DifferentialDrive("exact")(x, u, 0.3), DifferentialDrive("euler")(x, u, 0.3)
    )
    u = torch.tensor([1.5, 0.8])
    small = DifferentialDrive("exact")(x, u, 1e-4) - DifferentialDrive("euler")(x, u, 1e-4)
    assert small.abs().max() < 1e-8  # the two agree to O(τ²)


def test_heading_wraps():
    out = DifferentialDrive()(torch.tensor([0.0, 0.0, 3.1]), torch.tensor([0.0, 1.0]), 0.1)
    torch.testing.assert_close(out[2], torch.tensor(3.2 - 2 * math.pi))


def test_wheel_speeds_match_body_velocity():
    """v_R = ω(r + ℓ/2), v_L = ω(r − ℓ/2) for a turn of radius r."""
    axle, omega, radius = 0.5, 0.4, 2.0
    wheels = torch.tensor([omega * (radius - axle / 2), omega * (radius + axle / 2)])
    a = DifferentialDrive(control="wheel_speeds", axle_length=axle)
    b = DifferentialDrive()
    x = torch.tensor([1.0, 1.0, 0.5])
    torch.testing.assert_close(a(x, wheels, 0.2), b(x, torch.tensor([omega * radius, omega]), 0.2))


@pytest.mark.parametrize("integration", ["exact", "euler"])
@pytest.mark.parametrize("model", ["diffdrive", "ackermann"])
def test_analytic_jacobian_equals_autodiff_and_finite_differences(integration, model):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 3, generator=gen)
    u = torch.randn(6, 2, generator=gen) * 0.5
    u[0, 1] = 0.0  # ω = 0 (φ = 0) exactly
    u[1, 1] = 1e-9
    m = DifferentialDrive(integration) if model == "diffdrive" else Ackermann(2.5, integration)
    _, jac = m.jacobian(x, u, 0.1)
    auto = vmap(jacfwd(lambda xx, uu: m(xx, uu, 0.1)))(x, u)
    torch.testing.assert_close(jac, auto, rtol=0, atol=1e-12)
    fd = central_difference(lambda xx: m(xx, u, 0.1), x)
    torch.testing.assert_close(jac, fd, rtol=0, atol=1e-7)


def test_control_jacobians_of_planar_step():
    from torchekf.models.diffdrive import planar_step, planar_step_jacobian

    gen = torch.Generator().manual_seed(1)
    x = torch.randn(5, 3, generator=gen)
    v, w = torch.randn(5, generator=gen), torch.randn(5, generator=gen)
    w[0] = 0.0
    _, dv, dw = planar_step_jacobian(x, v, w, 0.2)
    auto_v = vmap(jacfwd(lambda vv, xx, ww: planar_step(xx, vv, ww, 0.2)))(v, x, w)
    auto_w = vmap(jacfwd(lambda ww, xx, vv: planar_step(xx, vv, ww, 0.2)))(w, x, v)
    torch.testing.assert_close(dv, auto_v, rtol=0, atol=1e-12)
    torch.testing.assert_close(dw, auto_w, rtol=0, atol=1e-12)


def test_gradient_finite_at_zero_turn_rate():
    u = torch.tensor([1.0, 0.0], requires_grad=True)
    out = DifferentialDrive()(torch.zeros(3), u, 0.1)
    out.sum().backward()
    assert torch.isfinite(u.grad).all()
    torch.testing.assert_close(u.grad[1], torch.tensor(0.1 * 0.1 / 2 * 1.0 + 0.1))


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batched_equals_loop(shape):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(*shape, 3, generator=gen)
    u = torch.randn(*shape, 2, generator=gen)
    for m in (DifferentialDrive(), Ackermann(2.0)):
        out, jac = m.jacobian(x, u, 0.1)
        assert out.shape == (*shape, 3) and jac.shape == (*shape, 3, 3)
        flat_x, flat_u = x.reshape(-1, 3), u.reshape(-1, 2)
        for i in range(flat_x.shape[0]):
            o, j = m.jacobian(flat_x[i], flat_u[i], 0.1)
            torch.testing.assert_close(out.reshape(-1, 3)[i], o, rtol=0, atol=0)
            torch.testing.assert_close(jac.reshape(-1, 3, 3)[i], j, rtol=0, atol=0)


def test_ackermann_is_diffdrive_with_bicycle_yaw_rate():
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(4, 3, generator=gen)
    u = torch.stack((torch.rand(4, generator=gen) + 0.5, torch.rand(4, generator=gen) - 0.5), -1)
    car = Ackermann(wheelbase=2.7)
    omega = u[:, 0] * torch.tan(u[:, 1]) / 2.7
    expected = DifferentialDrive()(x, torch.stack((u[:, 0], omega), -1), 0.1)
    torch.testing.assert_close(car(x, u, 0.1), expected)


def test_gradcheck_wrt_learnable_geometry():
    x = torch.tensor([[0.1, 0.2, 0.3], [1.0, -1.0, 2.0]])
    u = torch.tensor([[1.0, 0.2], [0.5, -0.3]])
    car = Ackermann(2.5, learn_wheelbase=True)

    def f(log_l):
        car.log_wheelbase.data = log_l.detach()
        del car.log_wheelbase
        car.log_wheelbase = log_l
        out = car(x, u, 0.1)
        car.log_wheelbase = torch.nn.Parameter(log_l.detach())
        return out

    assert torch.autograd.gradcheck(f, (torch.tensor(math.log(2.5), requires_grad=True),))
    dd = DifferentialDrive(control="wheel_speeds", axle_length=0.4, learn_axle_length=True)
    out = dd(x, u, 0.1)
    out.sum().backward()
    assert dd.log_axle_length.grad is not None and dd.log_axle_length.grad.abs() > 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="integration must be"):
        DifferentialDrive("rk4")
    with pytest.raises(ValueError, match="axle_length must be > 0"):
        DifferentialDrive(control="wheel_speeds")
    with pytest.raises(ValueError, match="wheelbase must be a finite number > 0"):
        Ackermann(0.0)
