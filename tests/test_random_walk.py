"""RandomWalkStates: the base model's values untouched, constant extra states, F =
diag(F_base, I) against autodiff and central differences, G = (G_base; 0), names and
indices, simulated random walks with the variance of Q, spec round trip, errors."""

from __future__ import annotations

import pytest
import torch
from helpers import central_difference, model_from_spec, model_outputs

from torchekf.filter import ExtendedKalmanFilter
from torchekf.lie import so3
from torchekf.models import (
    DifferentialDrive,
    LinearObservation,
    MotionModel,
    PositionSensor,
    QuadrotorDynamics,
    RandomWalkStates,
)
from torchekf.noise import DiagonalCovariance
from torchekf.sim import simulate
from torchekf.spec import build_filter, filter_spec

DT = 0.02


def quadrotor_with_biases() -> RandomWalkStates:
    base = QuadrotorDynamics(mass=1.2, inertia=(0.02, 0.03, 0.05), acceleration_state=True)
    return RandomWalkStates(base, {"b_g": 3, "b_a": 3})


def random_inputs(model, batch, gen):
    base = model.base
    p = torch.randn(*batch, 3, generator=gen)
    R = so3.exp(torch.randn(*batch, 3, generator=gen)).reshape(*batch, 9)
    rest = torch.randn(*batch, base.state_space.dim - 12, generator=gen)
    b = torch.randn(*batch, 6, generator=gen)
    x = torch.cat((p, R, rest, b), -1)
    u = torch.cat(
        (8.0 + torch.rand(*batch, 1, generator=gen), 0.1 * torch.randn(*batch, 3, generator=gen)),
        -1,
    )
    return x, u


def test_state_space_names_and_indices():
    model = quadrotor_with_biases()
    space = model.state_space
    assert space.names == ("p", "R", "v", "omega", "a", "b_g", "b_a")
    assert space.dim == 27 and space.tangent_dim == 21
    assert model.tangent_names[-6:] == ("b_g_x", "b_g_y", "b_g_z", "b_a_x", "b_a_y", "b_a_z")
    assert model.tangent_names[:15] == model.base.tangent_names
    assert model.position_indices == (0, 1, 2) and model.control_dim == 4
    planar = RandomWalkStates(DifferentialDrive(), {"offset": 2})
    assert planar.state_space.names == ("x", "offset")
    assert planar.state_space["x"] == DifferentialDrive().state_space
    assert planar.tangent_names[-2:] == ("offset_0", "offset_1")


def test_values_jacobian_and_control_jacobian():
    gen = torch.Generator().manual_seed(0)
    model = quadrotor_with_biases()
    space = model.state_space
    x, u = random_inputs(model, (4,), gen)
    y, F = model.jacobian(x, u, DT)
    torch.testing.assert_close(y[..., :21], model.base(x[..., :21], u, DT), atol=0, rtol=0)
    torch.testing.assert_close(y[..., 21:], x[..., 21:], atol=0, rtol=0)
    _, F_auto = MotionModel.jacobian(model, x, u, DT)
    torch.testing.assert_close(F, F_auto, atol=1e-10, rtol=0)
    zero = torch.zeros(4, space.tangent_dim)
    F_fd = central_difference(lambda d: space.local(y, model(space.retract(x, d), u, DT)), zero)
    torch.testing.assert_close(F, F_fd, atol=1e-7, rtol=0)
    torch.testing.assert_close(F[..., 15:, 15:], torch.eye(6).expand(4, 6, 6), atol=0, rtol=0)
    assert (F[..., :15, 15:] == 0).all() and (F[..., 15:, :15] == 0).all()
    G_fd = central_difference(lambda c: space.local(y, model(x, c, DT)), u)
    torch.testing.assert_close(model.control_jacobian(x, u, DT), G_fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batched_equals_loop(batch):
    gen = torch.Generator().manual_seed(1)
    model = quadrotor_with_biases()
    x, u = random_inputs(model, batch, gen)
    y, F = model.jacobian(x, u, DT)
    assert y.shape == (*batch, 27) and F.shape == (*batch, 21, 21)
    xf, uf = x.reshape(-1, 27), u.reshape(-1, 4)
    for i in range(xf.shape[0]):
        yi, Fi = model.jacobian(xf[i], uf[i], DT)
        torch.testing.assert_close(y.reshape(-1, 27)[i], yi, atol=1e-14, rtol=0)
        torch.testing.assert_close(F.reshape(-1, 21, 21)[i], Fi, atol=1e-14, rtol=0)


def test_simulated_biases_are_random_walks_with_the_variance_of_q():
    """b_T − b_0 over T steps has variance T σ_b² (σ_b the bias block of Q)."""
    model = RandomWalkStates(DifferentialDrive(), {"bias": 2})
    sigma = torch.tensor([0.01, 0.01, 0.01, 0.05, 0.2])
    H = torch.zeros(2, 5)
    H[0, 0] = H[1, 1] = 1.0
    sensor = LinearObservation(H, state_space=model.state_space)
    ekf = ExtendedKalmanFilter(
        model, DiagonalCovariance(sigma), {"pos": sensor}, {"pos": DiagonalCovariance([0.1, 0.1])}
    )
    gen = torch.Generator().manual_seed(2)
    steps, batch = 50, 4000
    controls = torch.zeros(batch, steps, 2)
    x0 = torch.zeros(batch, 5)
    data = simulate(ekf, controls, x0, torch.full((5,), 0.1), 0.1, generator=gen)
    drift = data["states"][:, -1, 3:]
    var = drift.var(0)
    expected = steps * sigma[3:] ** 2
    # 4000 samples: the sample variance is within ±10 % of the truth with > 99.9 % probability.
    torch.testing.assert_close(var, expected, rtol=0.1, atol=0)


def test_spec_round_trip_and_filter_building():
    model = quadrotor_with_biases()
    spec = model.spec()
    assert spec == {
        "class": "RandomWalkStates",
        "base": model.base.spec(),
        "states": {"b_g": 3, "b_a": 3},
    }
    ekf = build_filter(
        {
            "motion": spec,
            "process_noise": {"std": [0.1] * 21},
            "sensors": {"gps": {"model": {"class": "PositionSensor"}, "noise": {"std": [1.0] * 3}}},
        }
    )
    assert isinstance(ekf.motion, RandomWalkStates)
    assert ekf.sensors["gps"].state_space == model.state_space  # the motion model's space
    gen = torch.Generator().manual_seed(4)
    x, u = random_inputs(model, (3,), gen)
    torch.testing.assert_close(
        model_outputs(model_from_spec(spec), x, u, DT),
        model_outputs(model, x, u, DT),
        rtol=1e-14,
        atol=1e-14,
    )
    # Through the filter spec as well: the rebuilt filter's models, not its spec, compared.
    again = build_filter(filter_spec(ekf))
    torch.testing.assert_close(
        model_outputs(again.motion, x, u, DT), model_outputs(ekf.motion, x, u, DT), rtol=0, atol=0
    )
    torch.testing.assert_close(
        model_outputs(again.sensors["gps"], x), model_outputs(ekf.sensors["gps"], x), rtol=0, atol=0
    )
    torch.testing.assert_close(again.state_dict(), ekf.state_dict(), rtol=0, atol=0)


def test_bad_arguments():
    base = QuadrotorDynamics()
    with pytest.raises(TypeError, match="base must be a MotionModel"):
        RandomWalkStates(PositionSensor(), {"b": 3})
    with pytest.raises(ValueError, match="states must be a non-empty mapping"):
        RandomWalkStates(base, {})
    with pytest.raises(ValueError, match="'omega' must be a new component name"):
        RandomWalkStates(base, {"omega": 3})
    with pytest.raises(ValueError, match=r"states\['b'\] must be a positive integer size"):
        RandomWalkStates(base, {"b": 0})
    model = RandomWalkStates(base, {"b": 3})
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 21\)"):
        model(torch.zeros(18), torch.zeros(4), DT)
