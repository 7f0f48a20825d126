"""Encoder-driven differential drive: ticks → wheel distances → (v, ω), hand cases,
equivalence with DifferentialDrive, Jacobians vs autodiff and central finite
differences, batching, gradcheck w.r.t. the learnable geometry, spec, errors."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import central_difference
from torch.func import functional_call, jacfwd, vmap

from torchekf.models import DifferentialDrive
from torchekf.models.base import MotionModel
from torchekf.models.encoders import EncoderDifferentialDrive


def ticks(num=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    u = torch.round(100 + 40 * torch.randn(num, 2, generator=gen))
    u[0] = torch.tensor([120.0, 120.0])  # straight: ω = 0 exactly
    u[1] = torch.tensor([-50.0, 50.0])  # turn on the spot: v = 0
    return u


def states(num=6, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(num, 3, generator=gen)
    x[:, 2] = torch.rand(num, generator=gen) * 2 * math.pi - math.pi
    return x


def test_straight_line_by_hand():
    """Both wheels N ticks: a straight line of N·π·D/ticks_per_revolution."""
    enc = EncoderDifferentialDrive(wheel_diameter=0.2, axle_length=0.5, ticks_per_revolution=360)
    theta = 0.7
    out = enc(torch.tensor([1.0, 2.0, theta]), torch.tensor([90.0, 90.0]), 0.1)
    dist = 90 * math.pi * 0.2 / 360
    expected = torch.tensor([1.0 + dist * math.cos(theta), 2.0 + dist * math.sin(theta), theta])
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(enc.meters_per_tick, torch.tensor(math.pi * 0.2 / 360))


def test_turn_on_the_spot_by_hand():
    """Opposite ticks n: each wheel travels k n on a circle of radius ℓ/2, Δθ = 2 k n / ℓ."""
    enc = EncoderDifferentialDrive(0.1, 0.4, ticks_per_revolution=1024)
    n = 200.0
    out = enc(torch.zeros(3), torch.tensor([-n, n]), 0.05)
    turn = 2 * (math.pi * 0.1 / 1024) * n / 0.4
    torch.testing.assert_close(out, torch.tensor([0.0, 0.0, turn]))


def test_body_velocity_from_ticks():
    enc = EncoderDifferentialDrive(0.15, 0.5, 500)
    k = math.pi * 0.15 / 500
    v, omega = enc.body_velocity(torch.tensor([100.0, 140.0]), 0.2)
    torch.testing.assert_close(v, torch.tensor(k * 240 / (2 * 0.2)))
    torch.testing.assert_close(omega, torch.tensor(k * 40 / (0.5 * 0.2)))


@pytest.mark.parametrize("integration", ["exact", "euler"])
def test_ticks_give_the_differential_drive_step(integration):
    enc = EncoderDifferentialDrive(0.12, 0.45, 720, integration=integration)
    x, u, dt = states(), ticks(), 0.1
    k = math.pi * 0.12 / 720
    left, right = k * u[:, 0], k * u[:, 1]
    velocity = torch.stack(((left + right) / (2 * dt), (right - left) / (0.45 * dt)), -1)
    expected = DifferentialDrive(integration)(x, velocity, dt)
    torch.testing.assert_close(enc(x, u, dt), expected, rtol=0, atol=1e-14)
    wheels = DifferentialDrive(integration, control="wheel_speeds", axle_length=0.45)
    speeds = torch.stack((left, right), -1) / dt
    torch.testing.assert_close(enc(x, u, dt), wheels(x, speeds, dt), rtol=0, atol=1e-14)


def test_step_does_not_depend_on_dt():
    enc = EncoderDifferentialDrive(0.12, 0.45, 720)
    x, u = states(), ticks()
    torch.testing.assert_close(enc(x, u, 0.05), enc(x, u, 0.4), rtol=0, atol=1e-13)


@pytest.mark.parametrize("integration", ["exact", "euler"])
def test_analytic_jacobian_equals_autodiff_and_finite_differences(integration):
    enc = EncoderDifferentialDrive(0.12, 0.45, 720, integration=integration)
    x, u, dt = states(), ticks(), 0.1
    nxt, jac = enc.jacobian(x, u, dt)
    torch.testing.assert_close(nxt, enc(x, u, dt), rtol=0, atol=0)
    nxt_auto, jac_auto = MotionModel.jacobian(enc, x, u, dt)
    torch.testing.assert_close(nxt, nxt_auto, rtol=0, atol=0)
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)
    plain = vmap(jacfwd(lambda xx, uu: enc(xx, uu, dt)))(x, u)
    torch.testing.assert_close(jac, plain, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        jac, central_difference(lambda xx: enc(xx, u, dt), x), atol=1e-7, rtol=0
    )


@pytest.mark.parametrize("integration", ["exact", "euler"])
def test_control_jacobian_equals_autodiff(integration):
    enc = EncoderDifferentialDrive(0.12, 0.45, 720, integration=integration)
    x, u, dt = states(), ticks(), 0.1
    jac_u = enc.control_jacobian(x, u, dt)
    assert jac_u.shape == (6, 3, 2)
    auto = vmap(jacfwd(lambda uu, xx: enc(xx, uu, dt)))(u, x)
    torch.testing.assert_close(jac_u, auto, rtol=0, atol=1e-12)
    fd = central_difference(lambda uu: enc(x, uu, dt), u, eps=1e-4)
    torch.testing.assert_close(jac_u, fd, rtol=0, atol=1e-9)


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batched_equals_loop(shape):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(*shape, 3, generator=gen)
    u = torch.randn(*shape, 2, generator=gen) * 100
    enc = EncoderDifferentialDrive(0.12, 0.45, 720)
    out, jac = enc.jacobian(x, u, 0.1)
    assert out.shape == (*shape, 3) and jac.shape == (*shape, 3, 3)
    flat_x, flat_u = x.reshape(-1, 3), u.reshape(-1, 2)
    for i in range(flat_x.shape[0]):
        o, j = enc.jacobian(flat_x[i], flat_u[i], 0.1)
        torch.testing.assert_close(out.reshape(-1, 3)[i], o, rtol=0, atol=1e-15)
        torch.testing.assert_close(jac.reshape(-1, 3, 3)[i], j, rtol=0, atol=1e-15)


def test_gradcheck_wrt_log_wheel_diameter_and_log_axle_length():
    enc = EncoderDifferentialDrive(
        0.12, 0.45, 720, learn_wheel_diameter=True, learn_axle_length=True
    )
    assert {name for name, _ in enc.named_parameters()} == {
        "log_wheel_diameter",
        "log_axle_length",
    }
    x, u = states(), ticks()

    def step(log_d, log_l):
        params = {"log_wheel_diameter": log_d, "log_axle_length": log_l}
        return functional_call(enc, params, (x, u, 0.1))

    def state_jacobian(log_d, log_l):
        """The analytic F with the parameters swapped for plain tensors (then restored)."""
        saved = enc.log_wheel_diameter, enc.log_axle_length
        del enc.log_wheel_diameter, enc.log_axle_length
        enc.log_wheel_diameter, enc.log_axle_length = log_d, log_l
        try:
            return enc.jacobian(x, u, 0.1)[1]
        finally:
            del enc.log_wheel_diameter, enc.log_axle_length
            enc.log_wheel_diameter, enc.log_axle_length = saved

    log_d = torch.tensor(math.log(0.12), requires_grad=True)
    log_l = torch.tensor(math.log(0.45), requires_grad=True)
    assert torch.autograd.gradcheck(step, (log_d, log_l))
    assert torch.autograd.gradcheck(state_jacobian, (log_d, log_l))
    assert isinstance(enc.log_wheel_diameter, torch.nn.Parameter)
    # Gradients reach the parameters through the analytic F as well.
    _, jac = enc.jacobian(x, u, 0.1)
    jac.sum().backward()
    assert enc.log_wheel_diameter.grad.abs() > 0 and enc.log_axle_length.grad.abs() > 0


def test_fixed_geometry_is_not_a_parameter():
    enc = EncoderDifferentialDrive(0.12, 0.45)
    assert list(enc.parameters()) == []
    assert enc.ticks_per_revolution == 360.0
    torch.testing.assert_close(enc.wheel_diameter, torch.tensor(0.12))
    torch.testing.assert_close(enc.axle_length, torch.tensor(0.45))


def test_spec_rebuilds_the_model():
    enc = EncoderDifferentialDrive(0.12, 0.45, 1024, "euler", learn_wheel_diameter=True)
    spec = enc.spec()
    assert spec["class"] == "EncoderDifferentialDrive"
    rebuilt = EncoderDifferentialDrive(**{k: v for k, v in spec.items() if k != "class"})
    assert rebuilt.spec() == spec
    x, u = states(), ticks()
    torch.testing.assert_close(rebuilt(x, u, 0.1), enc(x, u, 0.1), rtol=0, atol=1e-15)
    assert enc.tangent_names == ("x", "y", "theta") and enc.position_indices == (0, 1)
    assert enc.control_dim == 2


def test_bad_arguments():
    with pytest.raises(ValueError, match="wheel_diameter must be a finite number > 0"):
        EncoderDifferentialDrive(0.0, 0.5)
    with pytest.raises(ValueError, match="wheel_diameter must be a finite number > 0"):
        EncoderDifferentialDrive("big", 0.5)
    with pytest.raises(ValueError, match="axle_length must be a finite number > 0"):
        EncoderDifferentialDrive(0.1, -0.5)
    with pytest.raises(ValueError, match="ticks_per_revolution must be a finite number > 0"):
        EncoderDifferentialDrive(0.1, 0.5, ticks_per_revolution=0)
    with pytest.raises(ValueError, match="ticks_per_revolution must be a finite number > 0"):
        EncoderDifferentialDrive(0.1, 0.5, ticks_per_revolution=math.inf)
    with pytest.raises(ValueError, match="integration must be"):
        EncoderDifferentialDrive(0.1, 0.5, integration="rk4")
