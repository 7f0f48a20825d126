"""A new landmark sensor is one projection: a bearing-elevation sensor written here, as a
user would, works unchanged on a planar pose, a 3-D pose and a p/R product state.

The sensor measures the direction of each landmark's sensor-frame point p_s = (X, Y, Z),

    z = (α, ε) = (atan2(Y, X), atan2(Z, ρ)),   ρ = ‖(X, Y)‖,   α wrapped to (−π, π],

with J_π = [[−Y, X, 0] / ρ², [−Z X, −Z Y, ρ²] / (ρ r²)], r = ‖p_s‖. It implements
``project_jacobian`` only (and declares its measurement space and names); the pose frame,
the mount, H_x, H_m, validity, simulation, filtering and gradients come from
:class:`~torchekf.models.LandmarkSensor` and the filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from helpers import central_difference
from torch import Tensor
from torch.func import jacfwd, vmap

from torchekf.filter import ExtendedKalmanFilter
from torchekf.frames import Mount, stack_matrix
from torchekf.lie import se3, so3
from torchekf.lie_spaces import SE3Space
from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.models import (
    DifferentialDrive,
    LandmarkSensor,
    ObservationModel,
    PoseKinematics,
    QuadrotorDynamics,
    RandomWalkStates,
)
from torchekf.noise import DiagonalCovariance
from torchekf.report import nis_ratio
from torchekf.sim import simulate

JAC_TOL = {"rtol": 1e-7, "atol": 1e-7}


class BearingElevation(LandmarkSensor):
    """Bearing α and elevation ε of K landmarks in the sensor frame (module docstring).

    Args:
        landmarks: the map ``(K, 3)``.
        extrinsic: M ``(4, 4)``, p_sensor = M p_body; None = identity.
        learn_extrinsic: learn the sensor's position and a rotation correction.
        state_space: the body state (any planar or 3-D pose state); None = ``SE3Space()``.
    """

    measurement_space = VectorSpace(2, angle_indices=(0,))
    measurement_names = ("bearing", "elevation")

    def __init__(self, landmarks, extrinsic=None, learn_extrinsic=False, state_space=None):
        super().__init__()
        mount = Mount(extrinsic, learn_translation=learn_extrinsic, learn_rotation=learn_extrinsic)
        self._setup(landmarks, mount, state_space)

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        x, y, z = points.unbind(-1)
        rho2 = x * x + y * y
        rho = torch.sqrt(rho2)
        r2 = rho2 + z * z
        zero = torch.zeros_like(x)
        jac = stack_matrix(
            [
                [-y / rho2, x / rho2, zero],
                [-z * x / (rho * r2), -z * y / (rho * r2), rho / r2],
            ]
        )
        return torch.stack((wrap_angle(torch.atan2(y, x)), torch.atan2(z, rho)), -1), jac


def ring(num: int = 6, radius: float = 6.0) -> Tensor:
    """Landmarks on a circle around the origin at heights from −0.5 to 2 m."""
    angle = torch.linspace(0.0, 2.0 * math.pi, num + 1)[:-1] + 0.2
    height = torch.linspace(-0.5, 2.0, num)
    return torch.stack((radius * torch.cos(angle), radius * torch.sin(angle), height), -1)


def mount_extrinsic() -> Tensor:
    """A sensor 0.2 m ahead and 0.5 m above the body origin, yawed 0.3 and pitched 0.1 rad."""
    rot = so3.exp(torch.tensor([0.0, 0.0, 0.3])) @ so3.exp(torch.tensor([0.0, 0.1, 0.0]))
    return se3.inverse(se3.from_rotation_translation(rot, torch.tensor([0.2, 0.0, 0.5])))


@dataclass
class Setup:
    """A motion model with its nominal control and start, and the process noise σ."""

    motion: object
    control: Tensor
    start: Tensor
    q_std: float


def setup(kind: str) -> Setup:
    if kind == "planar":
        return Setup(DifferentialDrive(), torch.tensor([1.0, 0.3]), torch.zeros(3), 0.01)
    if kind == "se3":
        start = SE3Space.from_rotation_translation(torch.eye(3), torch.tensor([0.0, 0.0, 1.0]))
        twist = torch.tensor([1.0, 0.0, 0.1, 0.05, -0.05, 0.3])
        return Setup(PoseKinematics(), twist, start, 0.01)
    motion = RandomWalkStates(QuadrotorDynamics(), {"b_g": 3, "b_a": 3})
    start = torch.cat((torch.tensor([0.0, 0.0, 1.0]), torch.eye(3).reshape(9), torch.zeros(12)))
    hover = torch.tensor([motion.base.hover_thrust().item(), 0.0, 0.0, 0.0])
    return Setup(motion, hover, start, 0.01)


KINDS = ["planar", "se3", "quadrotor_pr"]


def sensor_for(kind: str, learn_extrinsic: bool = False) -> BearingElevation:
    space = setup(kind).motion.state_space
    return BearingElevation(ring(), mount_extrinsic(), learn_extrinsic, state_space=space)


def random_states(kind: str, batch: int, seed: int = 0) -> Tensor:
    space = setup(kind).motion.state_space
    gen = torch.Generator().manual_seed(seed)
    delta = 0.3 * torch.randn(batch, space.tangent_dim, generator=gen)
    return space.retract(setup(kind).start.expand(batch, -1), delta)


def test_projection_by_hand():
    # Identity mount and pose: p_s = m. (1, 1, √2): ρ = √2, r = 2, α = π/4, ε = π/4;
    # (−2, 0, 0): α = π (wrapped from atan2(0, −2) = π), ε = 0; (0, −3, −3): α = −π/2,
    # ε = −π/4. J at (1, 1, √2): [[−1, 1, 0]/2, [−√2, −√2, 2]/(√2 · 4)].
    sensor = BearingElevation([[1.0, 1.0, math.sqrt(2.0)], [-2.0, 0.0, 0.0], [0.0, -3.0, -3.0]])
    z = sensor(SE3Space.from_rotation_translation(torch.eye(3), torch.zeros(3)))
    expected = torch.tensor(
        [[math.pi / 4, math.pi / 4], [math.pi, 0.0], [-math.pi / 2, -math.pi / 4]]
    )
    torch.testing.assert_close(z, expected, rtol=0, atol=1e-15)
    _, jac = sensor.project_jacobian(torch.tensor([1.0, 1.0, math.sqrt(2.0)]))
    s = math.sqrt(2.0)
    hand = torch.tensor([[-0.5, 0.5, 0.0], [-s / (4 * s), -s / (4 * s), 2 / (4 * s)]])
    torch.testing.assert_close(jac, hand, rtol=0, atol=1e-15)
    assert not sensor.has_inverse


@pytest.mark.parametrize("kind", KINDS)
def test_jacobians_match_autodiff_and_differences(kind):
    sensor = sensor_for(kind)
    space = sensor.state_space
    x = random_states(kind, 4)
    z, h_x, h_m, valid = sensor.measure(x)
    assert valid.all()
    _, auto = ObservationModel._autodiff_jacobian(sensor, x)
    zero = torch.zeros(4, space.tangent_dim)
    fd = central_difference(
        lambda d: sensor.measurement_space.local(z, sensor(space.retract(x, d))), zero
    )
    torch.testing.assert_close(h_x, auto, **JAC_TOL)
    torch.testing.assert_close(h_x, fd, **JAC_TOL)
    # H_m: landmark k's prediction depends on landmark k only, so one difference per
    # coordinate (all landmarks moved together) gives every block.
    points = sensor.landmarks.expand(4, -1, -1)
    local = sensor.measurement_space.local
    fd_m = central_difference(lambda m: local(z, sensor.measure(x, m)[0]), points)
    torch.testing.assert_close(h_m, fd_m, **JAC_TOL)
    auto_m = vmap(lambda x1, m1: jacfwd(lambda m: sensor.measure(x1, m)[0])(m1))(x, points)
    k = torch.arange(sensor.num_landmarks)
    torch.testing.assert_close(h_m, auto_m[:, k, :, k].transpose(0, 1), **JAC_TOL)


def simulated(kind: str, sensor: BearingElevation, r_std: float, batch: int = 16, steps: int = 40):
    """A filter of ``setup(kind)`` with ``sensor`` and data simulated with it."""
    spec = setup(kind)
    d = spec.motion.state_space.tangent_dim
    ekf = ExtendedKalmanFilter(
        spec.motion,
        DiagonalCovariance([spec.q_std] * d),
        {"bearing": sensor},
        {"bearing": DiagonalCovariance([r_std, r_std])},
    )
    gen = torch.Generator().manual_seed(7)
    control = spec.control + 0.05 * torch.randn(batch, steps, spec.control.shape[0], generator=gen)
    start = spec.start.expand(batch, -1)
    data = simulate(ekf, control, start, torch.full((d,), 0.02), 0.05, generator=gen)
    return ekf, data


def run(ekf, data):
    return ekf(
        data["controls"],
        {"bearing": data["meas_bearing"]},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {"bearing": data["mask_bearing"]},
    )


@pytest.mark.parametrize("kind", KINDS)
def test_simulate_and_filter_are_consistent(kind):
    ekf, data = simulated(kind, sensor_for(kind), r_std=0.01)
    assert data["mask_bearing"].all(), "every landmark is off the sensor's z axis"
    result = run(ekf, data)
    assert torch.isfinite(result.mean).all() and torch.isfinite(result.log_likelihood).all()
    assert abs(nis_ratio(result) - 1.0) < 0.06
    # The same data filtered with R's σ doubled: NIS ≈ 1/4, the check is not blind.
    wrong = ExtendedKalmanFilter(
        ekf.motion,
        ekf.process_noise,
        {"bearing": ekf.sensors["bearing"]},
        {"bearing": DiagonalCovariance([0.02, 0.02])},
    )
    assert nis_ratio(run(wrong, data)) < 0.4


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_reach_the_noise_and_the_mount(kind):
    ekf, data = simulated(
        kind, sensor_for(kind, learn_extrinsic=True), r_std=0.01, batch=2, steps=5
    )
    loss = -run(ekf, data).log_likelihood.sum()
    loss.backward()
    mount = ekf.sensors["bearing"].mount
    for name, param in [
        ("R log-std", ekf.measurement_noise["bearing"].log_std),
        ("mount translation", mount.translation),
        ("mount rotation", mount.rotation_correction),
    ]:
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert (param.grad != 0).all(), name
