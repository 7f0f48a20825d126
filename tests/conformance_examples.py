"""One example per built-in model, for the conformance suite (tests/test_conformance.py).

:data:`EXAMPLES` maps every class name of ``MotionModel.registry`` and
``ObservationModel.registry`` to an :class:`Example`: how to build the model with every
calibration value learnable, a nominal state around which random valid states are
drawn (landmarks in view, in front of the camera), the control and step, the model
that completes a filter with it, and one case computed by hand (the derivation is in
the comment beside it; the expected values are written as the closed forms found).

Everything is built lazily, from plain data, so that a model or a state built under
another default dtype (the float32 check) really is of that dtype.

Recurring geometry (exact in floating point):

* R_z(π/2) = [[0, −1, 0], [1, 0, 0], [0, 0, 1]] maps (x, y, z) ↦ (−y, x, z), its
  transpose (x, y, z) ↦ (y, −x, z);
* the optical rotation A = [[0, −1, 0], [0, 0, −1], [1, 0, 0]] (body x forward, y left,
  z up → camera x right, y down, z forward) maps (x, y, z) ↦ (−y, −z, x).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from torchekf.lie import so3
from torchekf.lie_spaces import QuaternionSpace, SE3Space
from torchekf.manifolds import Manifold
from torchekf.models import (
    IMU,
    Ackermann,
    BearingSensor,
    ConstantVelocity,
    DifferentialDrive,
    EncoderDifferentialDrive,
    LandmarkPositionSensor,
    LinearMotion,
    LinearObservation,
    PinholeDepthCamera,
    PoseKinematics,
    PositionSensor,
    QuadrotorDynamics,
    QuaternionKinematics,
    RadialPinholeCamera,
    RandomWalkStates,
    RangeAzimuthElevationLidar,
    RangeAzimuthLidar,
    RangeBearingSensor,
    RangeSensor,
    RigidBodyDynamics,
    RotationKinematics,
    SE3Odometry,
    StereoCamera,
)
from torchekf.models.base import Model

__all__ = ["EXAMPLES", "Example"]

G = 9.81
RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
RZ180 = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
EYE3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
# Camera at t_s = (0, 0, 0.5) in the body, looking forward: M = [A | −A t_s], −A t_s = (0, 0.5, 0).
CAMERA_EXTRINSIC = [
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 0.5],
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
]
# Lidar at t_s = (0.5, 0, 1) in the body, yawed by π/2: A = R_z(π/2)ᵀ, c = −A t_s = (0, 0.5, −1).
LIDAR_EXTRINSIC = [
    [0.0, 1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0, 0.5],
    [0.0, 0.0, 1.0, -1.0],
    [0.0, 0.0, 0.0, 1.0],
]
# A landmark-position sensor: p_s = A q + c with the optical A and c = (0.1, 0.2, 0.3).
POSITION_EXTRINSIC = [
    [0.0, -1.0, 0.0, 0.1],
    [0.0, 0.0, -1.0, 0.2],
    [1.0, 0.0, 0.0, 0.3],
    [0.0, 0.0, 0.0, 1.0],
]
INTRINSICS = {"fx": 500.0, "fy": 400.0, "cx": 320.0, "cy": 240.0, "skew": 2.0}
CAMERA_LANDMARKS = [[0.0, 6.0, 1.5], [3.0, 8.0, 0.0]]
LIDAR_LANDMARKS = [[-2.0, 5.5, 1.0], [1.0, 6.0, 4.0], [3.0, 0.5, 1.0]]
SCANNER_LANDMARKS = [[-2.0, 5.5], [1.0, 6.0], [3.0, 0.5]]
RANGE_BEARING_LANDMARKS = [[1.75, 2.5], [-1.25, -0.5], [0.75, 4.5]]
LEVEL_IMU_ROTATION = RZ90


@dataclass(frozen=True)
class Example:
    """How the conformance suite exercises one built-in model.

    Attributes:
        build: the model with every calibration value learnable, from plain data.
        state: the nominal state ``(n,)``; random states are ``state ⊕ spread · N(0, I)``.
        spread: standard deviation of those tangent perturbations.
        control: the nominal control ``(du,)`` of the model (motion) or of the partner
            motion model (sensor).
        hand: ``(inputs, expected)``: the model called on ``inputs`` — ``(x,)`` or
            ``(x, u, dt)`` — returns ``expected`` (computed by hand).
        partner: the model completing a filter: a sensor of the motion model's state
            space, or a motion model of the sensor's; None when no built-in fits.
        no_partner: why there is no partner (then the export check is skipped).
        dt: step length of the motion (the model's or the partner's).
    """

    build: Callable[[], Model]
    state: Callable[[], Tensor]
    hand: Callable[[], tuple[tuple, Tensor]]
    control: Callable[[], Tensor]
    partner: Callable[[Manifold], Model] | None
    spread: float = 0.1
    no_partner: str = ""
    dt: float = 0.1


def vec(*values: float) -> Tensor:
    """A float64 vector."""
    return torch.tensor(values, dtype=torch.float64)


def mat(rows) -> Tensor:
    """A float64 matrix."""
    return torch.tensor(rows, dtype=torch.float64)


def flat(rows) -> list[float]:
    """A matrix's entries row-major (SO3Space / SE3Space layouts)."""
    return [float(v) for row in rows for v in row]


def pose(rotation, position) -> Tensor:
    """An SE3Space point ``[R | p]`` row-major from R ``(3, 3)`` and p ``(3,)``."""
    rot = torch.as_tensor(rotation, dtype=torch.float64)
    return SE3Space.from_rotation_translation(rot, vec(*position))


def rotvec(*phi: float) -> Tensor:
    """R = exp(φ^) ``(3, 3)``, float64."""
    return so3.exp(vec(*phi))


# --- partners: a model of the same state space that completes a filter ---------------


def planar_motion(space: Manifold) -> Model:
    """Differential drive, for sensors on a planar pose."""
    return DifferentialDrive()


def pose_motion(space: Manifold) -> Model:
    """Pose kinematics, for sensors on an SE(3) pose."""
    return PoseKinematics()


def biased_quadrotor(space: Manifold) -> Model:
    """The quadrotor with gyro and accel bias random walks: the IMU's default space."""
    return RandomWalkStates(QuadrotorDynamics(), {"b_g": 3, "b_a": 3})


def position_fix(space: Manifold) -> Model:
    """A GPS on a 3-D pose state."""
    return PositionSensor(state_space=space)


def linear_fix(space: Manifold) -> Model:
    """z = the first two entries of a vector state (x, y of a planar pose)."""
    rows = [[1.0 if j == i else 0.0 for j in range(space.dim)] for i in range(2)]
    return LinearObservation(rows, state_space=space)


# --- motion models -------------------------------------------------------------------


def ackermann_hand() -> tuple[tuple, Tensor]:
    # L = 2, v = 1, φ = π/4: ω = v tan φ / L = 0.5 rad/s; over τ = 0.2 s the car turns by
    # ωτ = 0.1 rad on a circle of radius v/ω = 2 m. From (1, 2, 0) heading +x the chord is
    # (2 sin 0.1, 2 (1 − cos 0.1)), and θ⁺ = 0.1.
    expected = vec(1.0 + 2.0 * math.sin(0.1), 2.0 + 2.0 * (1.0 - math.cos(0.1)), 0.1)
    return (vec(1.0, 2.0, 0.0), vec(1.0, math.pi / 4), 0.2), expected


def constant_velocity_hand() -> tuple[tuple, Tensor]:
    # (p, v) = ((1, 2), (3, −4)), τ = 0.5: p⁺ = p + τ v = (2.5, 0), v⁺ = v.
    return (vec(1.0, 2.0, 3.0, -4.0), vec(0.0), 0.5), vec(2.5, 0.0, 3.0, -4.0)


def diffdrive_hand() -> tuple[tuple, Tensor]:
    # Wheel speeds (v_L, v_R) = (0.75, 1.25), ℓ = 0.5: v = 1, ω = 0.5 / 0.5 = 1. Over
    # τ = 0.5 an arc of radius 1 and angle 0.5: body-frame chord (sin 0.5, 1 − cos 0.5),
    # rotated by θ = π/2 to (−(1 − cos 0.5), sin 0.5). From (1, −1): x⁺ = cos 0.5,
    # y⁺ = −1 + sin 0.5, θ⁺ = π/2 + 0.5.
    expected = vec(math.cos(0.5), -1.0 + math.sin(0.5), math.pi / 2 + 0.5)
    return (vec(1.0, -1.0, math.pi / 2), vec(0.75, 1.25), 0.5), expected


def encoder_hand() -> tuple[tuple, Tensor]:
    # D = 0.2, N = 100: k = π D / N = 0.002π m/tick; ticks (75, 125) → wheel distances
    # (0.15π, 0.25π), mean 0.2π, heading change (0.25π − 0.15π)/ℓ = 0.1π/0.5 = 0.2π: an
    # arc of radius 0.2π / 0.2π = 1 from the origin heading +x, whatever τ.
    angle = 0.2 * math.pi
    expected = vec(math.sin(angle), 1.0 - math.cos(angle), angle)
    return (vec(0.0, 0.0, 0.0), vec(75.0, 125.0), 0.3), expected


LINEAR_TRANSITION = [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.2, 0.0, 0.9]]
LINEAR_CONTROL = [[0.0], [1.0], [0.5]]


def linear_motion_hand() -> tuple[tuple, Tensor]:
    # F x = (1 + 0.5·2, 2, 0.2·1 + 0.9·3) = (2, 2, 2.9); B u = (0, 2, 1) for u = 2.
    return (vec(1.0, 2.0, 3.0), vec(2.0), 0.1), vec(2.0, 4.0, 3.9)


def screw_hand(dt: float) -> tuple[Tensor, Tensor]:
    # ζ τ = (v, ω) with ω = (0, 0, π/2), v = (π/2, 0, 0.5): a quarter turn about z on a
    # circle of radius |v_x|/|ω| = 1 (body chord (1, 1)) while rising by 0.5 along the
    # axis, so exp(ζ τ) = (R_z(π/2), (1, 1, 0.5)). From T = (R_z(π/2), (1, 2, 3)):
    # p⁺ = p + R_z(π/2)(1, 1, 0.5) = (1 − 1, 2 + 1, 3.5), R⁺ = R_z(π).
    twist = vec(math.pi / 2, 0.0, 0.5, 0.0, 0.0, math.pi / 2) / dt
    return twist, pose(RZ180, (0.0, 3.0, 3.5))


def pose_kinematics_hand() -> tuple[tuple, Tensor]:
    twist, expected = screw_hand(0.5)
    return (pose(RZ90, (1.0, 2.0, 3.0)), twist, 0.5), expected


def odometry_hand() -> tuple[tuple, Tensor]:
    # The same screw as a displacement log(ₜT_{t+1}); dt (0.7) is ignored.
    twist, expected = screw_hand(1.0)
    return (pose(RZ90, (1.0, 2.0, 3.0)), twist, 0.7), expected


QUAD_MASS, QUAD_INERTIA = 2.0, [0.01, 0.02, 0.03]


def quadrotor_hand_parts() -> tuple[Tensor, Tensor, float, Tensor]:
    # m = 2, J = diag(0.01, 0.02, 0.03), τ_s = 0.1, level (R = I) at p = (1, 2, 3) with
    # v = (0.5, 0, 0), ω = (1, 1, 0); thrust ρ = 4g: a = −g e₃ + (ρ/m) e₃ = g e₃, so
    # p⁺ = p + τ v + ½ τ² a = (1.05, 2, 3 + 0.005 g), v⁺ = v + τ a = (0.5, 0, 0.1 g).
    # Jω = (0.01, 0.02, 0), ω × Jω = (0, 0, 0.01); torque (0.02, 0, 0.03):
    # ω̇ = J⁻¹(0.02, 0, 0.02) = (2, 0, 2/3), ω⁺ = (1.2, 1, 1/15).
    # R⁺ = exp(τ ω^): axis n = (1, 1, 0)/√2, angle θ = 0.1√2; Rodrigues with
    # K = n^, K² = n nᵀ − I gives the matrix below (c = cos θ, s = sin θ).
    theta = 0.1 * math.sqrt(2.0)
    c, s, r = math.cos(theta), math.sin(theta), 1.0 / math.sqrt(2.0)
    rot = [
        [(1 + c) / 2, (1 - c) / 2, s * r],
        [(1 - c) / 2, (1 + c) / 2, -s * r],
        [-s * r, s * r, c],
    ]
    state = torch.cat((vec(1.0, 2.0, 3.0), vec(*flat(EYE3)), vec(0.5, 0.0, 0.0), vec(1, 1, 0)))
    expected = torch.cat(
        (
            vec(1.05, 2.0, 3.0 + 0.005 * G),
            vec(*flat(rot)),
            vec(0.5, 0.0, 0.1 * G),
            vec(1.2, 1.0, 1.0 / 15.0),
        )
    )
    return state, vec(4.0 * G, 0.02, 0.0, 0.03), 0.1, expected


def quadrotor_hand() -> tuple[tuple, Tensor]:
    state, control, dt, expected = quadrotor_hand_parts()
    return (state, control, dt), expected


def random_walk_hand() -> tuple[tuple, Tensor]:
    # The quadrotor case; the biases (b_g, b_a) are carried over unchanged.
    state, control, dt, expected = quadrotor_hand_parts()
    biases = vec(0.1, -0.2, 0.3, -0.4, 0.5, -0.6)
    return (torch.cat((state, biases)), control, dt), torch.cat((expected, biases))


def quadrotor_state(*extra: float) -> Tensor:
    """A nominal flying quadrotor state (p, R, v, ω) plus ``extra`` entries."""
    rot = rotvec(0.1, -0.2, 0.3).reshape(9)
    return torch.cat(
        (vec(1.0, 2.0, 3.0), rot, vec(0.5, 0.0, 0.1), vec(0.2, -0.1, 0.3), vec(*extra))
    )


def rigid_body_hand() -> tuple[tuple, Tensor]:
    # m = 2, J = diag(0.1, 0.2, 0.3), τ_s = π/2; ζ = (v, ω) = ((1, 0, 0), (0, 0, 1)):
    # T⁺ = T exp(τ ζ^) is a quarter turn on a circle of radius 1 (body chord (1, 1, 0)),
    # so from T = (R_z(π/2), (1, 2, 3)): p⁺ = (1, 2, 3) + R_z(π/2)(1, 1, 0) = (0, 3, 3),
    # R⁺ = R_z(π). ad(ζ)ᵀ M ζ = (−m ω × v, −ω × Jω) = (−2 e_y, 0) (Jω ∥ ω); with the
    # wrench (f, τ) = ((0, 1, 0), (0.1, 0, 0)) the rhs is (0, −1, 0, 0.1, 0, 0) and
    # M⁻¹ rhs = (0, −0.5, 0, 1, 0, 0): ζ⁺ = ζ + τ_s M⁻¹ rhs = (1, −π/4, 0, π/2, 0, 1).
    state = torch.cat((pose(RZ90, (1.0, 2.0, 3.0)), vec(1, 0, 0, 0, 0, 1)))
    wrench = vec(0.0, 1.0, 0.0, 0.1, 0.0, 0.0)
    expected = torch.cat((pose(RZ180, (0.0, 3.0, 3.0)), vec(1, -math.pi / 4, 0, math.pi / 2, 0, 1)))
    return (state, wrench, math.pi / 2), expected


# R_z(π/2) R_x(π/2): rows (0, 0, 1), (1, 0, 0), (0, 1, 0) — the 120° turn about (1, 1, 1).
RZX = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]


def rotation_hand() -> tuple[tuple, Tensor]:
    # R⁺ = R exp(τ ω^) with R = R_z(π/2), ω = (1, 0, 0), τ = π/2: R_z(π/2) R_x(π/2),
    # R_x(π/2) = [[1, 0, 0], [0, 0, −1], [0, 1, 0]].
    return (vec(*flat(RZ90)), vec(1.0, 0.0, 0.0), math.pi / 2), vec(*flat(RZX))


def quaternion_hand() -> tuple[tuple, Tensor]:
    # q⁺ = q ∘ exp([0, τ ω / 2]) = q_z(π/2) ∘ q_x(π/2), q_z = (c, 0, 0, c), q_x = (c, c, 0, 0)
    # with c = 1/√2: w = c² = ½, v = c (c, 0, 0) + c (0, 0, c) + (0, 0, c) × (c, 0, 0)
    # = (½, 0, ½) + (0, ½, 0): q⁺ = (½, ½, ½, ½) (the 120° turn of the rotation case).
    c = 1.0 / math.sqrt(2.0)
    return (vec(c, 0.0, 0.0, c), vec(1.0, 0.0, 0.0), math.pi / 2), vec(0.5, 0.5, 0.5, 0.5)


# --- observation models --------------------------------------------------------------


def range_bearing_geometry() -> tuple[Tensor, list[float], list[float]]:
    # Robot (1, 1, π/2), sensor offset o = (0.5, 0.25): p_s = R(θ)ᵀ(m − p) − o with
    # R(π/2)ᵀ(x, y) = (y, −x). m₁ − p = (0.75, 1.5) → (1.5, −0.75) − o = (1, −1);
    # m₂ − p = (−2.25, −1.5) → (−1.5, 2.25) − o = (−2, 2); m₃ − p = (−0.25, 3.5) →
    # (3.5, 0.25) − o = (3, 0). Ranges √2, 2√2, 3; bearings −π/4, 3π/4, 0.
    ranges = [math.sqrt(2.0), 2.0 * math.sqrt(2.0), 3.0]
    bearings = [-math.pi / 4, 3 * math.pi / 4, 0.0]
    return vec(1.0, 1.0, math.pi / 2), ranges, bearings


def range_hand() -> tuple[tuple, Tensor]:
    state, ranges, _ = range_bearing_geometry()
    return (state,), vec(*ranges)[:, None]


def bearing_hand() -> tuple[tuple, Tensor]:
    state, _, bearings = range_bearing_geometry()
    return (state,), vec(*bearings)[:, None]


def range_bearing_hand() -> tuple[tuple, Tensor]:
    state, ranges, bearings = range_bearing_geometry()
    return (state,), torch.stack((vec(*ranges), vec(*bearings)), -1)


def camera_points() -> tuple[list[float], list[float]]:
    # Body pose (R_z(π/2), (1, 2, 0)) — the planar (1, 2, π/2); q = Rᵀ(m − p):
    # m₁ − p = (−1, 4, 1.5) → q = (4, 1, 1.5) → p_c = A q + (0, 0.5, 0) = (−1, −1, 4);
    # m₂ − p = (2, 6, 0) → q = (6, −2, 0) → p_c = (2, 0.5, 6).
    return [-1.0, -1.0, 4.0], [2.0, 0.5, 6.0]


def pinhole(point: list[float]) -> tuple[float, float]:
    # u = (f_x X + s Y)/Z + c_x, v = f_y Y/Z + c_y: for p_c = (−1, −1, 4),
    # u = −502/4 + 320 = 194.5, v = −400/4 + 240 = 140; for (2, 0.5, 6),
    # u = 1001/6 + 320, v = 200/6 + 240.
    x, y, z = point
    return (500.0 * x + 2.0 * y) / z + 320.0, 400.0 * y / z + 240.0


def depth_camera_hand() -> tuple[tuple, Tensor]:
    rows = [[*pinhole(p), p[2]] for p in camera_points()]
    return (vec(1.0, 2.0, math.pi / 2),), mat(rows)


def stereo_hand() -> tuple[tuple, Tensor]:
    # Disparity d = f_x b / Z with b = 0.2: 100/4 = 25 and 100/6.
    rows = [[*pinhole(p), 100.0 / p[2]] for p in camera_points()]
    return (pose(RZ90, (1.0, 2.0, 0.0)),), mat(rows)


DISTORTION = [-0.1, 0.02]


def radial_hand() -> tuple[tuple, Tensor]:
    # x_n = (X/Z, Y/Z) = (−¼, −¼) (r² = 1/8) and (1/3, 1/12) (r² = 17/144); the lens
    # scales x_n by g = 1 + a₁ r² + a₂ r⁴ (a₁ = −0.1, a₂ = 0.02), then
    # u = f_x x_d + s y_d + c_x, v = f_y y_d + c_y.
    rows = []
    for r2, (xn, yn) in ((1 / 8, (-0.25, -0.25)), (17 / 144, (1 / 3, 1 / 12))):
        g = 1.0 - 0.1 * r2 + 0.02 * r2 * r2
        rows.append([500.0 * g * xn + 2.0 * g * yn + 320.0, 400.0 * g * yn + 240.0])
    return (pose(RZ90, (1.0, 2.0, 0.0)),), mat(rows)


def lidar_hand() -> tuple[tuple, Tensor]:
    # Robot (1, 2, π/2); q = (y, −x, z) of m − p; p_s = A q + (0, 0.5, −1),
    # A (x, y, z) = (y, −x, z): m₁ − p = (−3, 3.5, 1) → q = (3.5, 3, 1) → p_s = (3, −3, 0);
    # m₂ − p = (0, 4, 4) → q = (4, 0, 4) → p_s = (0, −3.5, 3); m₃ − p = (2, −1.5, 1) →
    # q = (−1.5, −2, 1) → p_s = (−2, 2, 0). (r, α, ε) = (3√2, −π/4, 0),
    # (√21.25, −π/2, atan2(3, 3.5)), (2√2, 3π/4, 0).
    rows = [
        [3.0 * math.sqrt(2.0), -math.pi / 4, 0.0],
        [math.sqrt(21.25), -math.pi / 2, math.atan2(3.0, 3.5)],
        [2.0 * math.sqrt(2.0), 3 * math.pi / 4, 0.0],
    ]
    return (vec(1.0, 2.0, math.pi / 2),), mat(rows)


def scanner_hand() -> tuple[tuple, Tensor]:
    # The 2-D landmarks (z = 0) of the lidar case: p_s = (3, −3, −1), (0, −3.5, −1),
    # (−2, 2, −1); (ρ, α) = (3√2, −π/4), (3.5, −π/2), (2√2, 3π/4).
    rows = [
        [3.0 * math.sqrt(2.0), -math.pi / 4],
        [3.5, -math.pi / 2],
        [2.0 * math.sqrt(2.0), 0.75 * math.pi],
    ]
    return (vec(1.0, 2.0, math.pi / 2),), mat(rows)


def landmark_position_hand() -> tuple[tuple, Tensor]:
    # T = (R_z(π/2), (1, 2, 3)); m₁ − p = (0, 3, 0) → q = (3, 0, 0) → A q + c = (0, 0, 3) +
    # (0.1, 0.2, 0.3); m₂ − p = (−1, 0, 1) → q = (0, 1, 1) → A q = (−1, −1, 0), + c.
    return (pose(RZ90, (1.0, 2.0, 3.0)),), mat([[0.1, 0.2, 3.3], [-0.9, -0.8, 0.3]])


def position_hand() -> tuple[tuple, Tensor]:
    # z = p + R ℓ, ℓ = (0.5, −0.25, 1): R_z(π/2) ℓ = (0.25, 0.5, 1), p = (1, 2, 3).
    return (pose(RZ90, (1.0, 2.0, 3.0)),), mat([[1.25, 2.5, 4.0]])


def linear_observation_hand() -> tuple[tuple, Tensor]:
    # H x = (1, 0.5·2 + 2·4) for x = (1, 2, 3, 4).
    return (vec(1.0, 2.0, 3.0, 4.0),), mat([[1.0, 9.0]])


def imu_hand() -> tuple[tuple, Tensor]:
    # _B R_I = R_z(π/2), so Q = _B R_Iᵀ maps (x, y, z) ↦ (y, −x, z). ω = (1, 0, 2):
    # z_ω = Q ω + b_g = (0, −1, 2) + (0.01, 0.02, 0.03). R = R_x(π/2): s = Rᵀ g e₃ = (0, g, 0);
    # lever arm r = (0.1, 0, 0): ω × (ω × r) = ω (ω·r) − r |ω|² = (0.1 − 0.5, 0, 0.2);
    # f = (−0.4, g, 0.2), Q f = (g, 0.4, 0.2), z_a = Q f + b_a, b_a = (0.1, 0.2, 0.3).
    rx90 = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    state = torch.cat(
        (
            vec(1.0, 2.0, 3.0),
            vec(*flat(rx90)),
            vec(0.3, 0.2, 0.1),
            vec(1.0, 0.0, 2.0),
            vec(0.01, 0.02, 0.03),
            vec(0.1, 0.2, 0.3),
        )
    )
    return (state,), vec(0.01, -0.98, 2.03, G + 0.1, 0.6, 0.5)[None]


def imu_state() -> Tensor:
    """A nominal state of the IMU's default space (p, R, v, ω, b_g, b_a)."""
    return quadrotor_state(0.01, -0.02, 0.03, 0.1, -0.1, 0.05)


EXAMPLES: dict[str, Example] = {
    # ----- motion models -----
    "Ackermann": Example(
        build=lambda: Ackermann(2.0, learn_wheelbase=True),
        state=lambda: vec(1.0, -0.5, 0.3),
        control=lambda: vec(2.0, 0.2),
        hand=ackermann_hand,
        partner=linear_fix,
    ),
    "ConstantVelocity": Example(
        build=lambda: ConstantVelocity(2),
        state=lambda: vec(1.0, 2.0, 0.5, -0.3),
        control=lambda: vec(0.0),
        hand=constant_velocity_hand,
        partner=linear_fix,
    ),
    "DifferentialDrive": Example(
        build=lambda: DifferentialDrive(
            control="wheel_speeds", axle_length=0.5, learn_axle_length=True
        ),
        state=lambda: vec(1.0, -0.5, 0.3),
        control=lambda: vec(0.8, 1.2),
        hand=diffdrive_hand,
        partner=linear_fix,
    ),
    "EncoderDifferentialDrive": Example(
        build=lambda: EncoderDifferentialDrive(
            0.2, 0.5, 100, learn_wheel_diameter=True, learn_axle_length=True
        ),
        state=lambda: vec(1.0, -0.5, 0.3),
        control=lambda: vec(40.0, 60.0),
        hand=encoder_hand,
        partner=linear_fix,
    ),
    "LinearMotion": Example(
        build=lambda: LinearMotion(LINEAR_TRANSITION, LINEAR_CONTROL),
        state=lambda: vec(1.0, 2.0, 3.0),
        control=lambda: vec(0.5),
        hand=linear_motion_hand,
        partner=linear_fix,
    ),
    "PoseKinematics": Example(
        build=PoseKinematics,
        state=lambda: pose(rotvec(0.3, -0.2, 0.5), (1.0, 2.0, 0.5)),
        control=lambda: vec(1.0, 0.1, 0.0, 0.05, -0.1, 0.3),
        hand=pose_kinematics_hand,
        partner=position_fix,
    ),
    "QuadrotorDynamics": Example(
        build=lambda: QuadrotorDynamics(
            QUAD_MASS, QUAD_INERTIA, learn_mass=True, learn_inertia=True
        ),
        state=quadrotor_state,
        control=lambda: vec(2.0 * G + 1.0, 0.01, 0.0, -0.01),
        hand=quadrotor_hand,
        partner=position_fix,
    ),
    "QuaternionKinematics": Example(
        build=QuaternionKinematics,
        state=lambda: QuaternionSpace.from_matrix(rotvec(0.3, -0.2, 0.5)),
        control=lambda: vec(0.2, -0.4, 0.3),
        hand=quaternion_hand,
        partner=None,
        no_partner="no built-in sensor reads a QuaternionSpace state, and it has no calibration",
    ),
    "RandomWalkStates": Example(
        build=lambda: RandomWalkStates(
            QuadrotorDynamics(QUAD_MASS, QUAD_INERTIA, learn_mass=True, learn_inertia=True),
            {"b_g": 3, "b_a": 3},
        ),
        state=imu_state,
        control=lambda: vec(2.0 * G + 1.0, 0.01, 0.0, -0.01),
        hand=random_walk_hand,
        partner=lambda space: IMU(state_space=space),
    ),
    "RigidBodyDynamics": Example(
        build=lambda: RigidBodyDynamics(2.0, [0.1, 0.2, 0.3], learn_mass=True, learn_inertia=True),
        state=lambda: torch.cat(
            (pose(rotvec(0.3, -0.2, 0.5), (1.0, 2.0, 0.5)), vec(1.0, 0.2, -0.1, 0.3, -0.2, 0.5))
        ),
        control=lambda: vec(0.5, -0.2, 0.1, 0.01, 0.02, -0.03),
        hand=rigid_body_hand,
        partner=position_fix,
    ),
    "RotationKinematics": Example(
        build=RotationKinematics,
        state=lambda: rotvec(0.3, -0.2, 0.5).reshape(9),
        control=lambda: vec(0.2, -0.4, 0.3),
        hand=rotation_hand,
        partner=None,
        no_partner="no built-in sensor reads an SO3Space state alone, and it has no calibration",
    ),
    "SE3Odometry": Example(
        build=SE3Odometry,
        state=lambda: pose(rotvec(0.3, -0.2, 0.5), (1.0, 2.0, 0.5)),
        control=lambda: vec(0.1, 0.01, 0.0, 0.005, -0.01, 0.03),
        hand=odometry_hand,
        partner=position_fix,
    ),
    # ----- observation models -----
    "BearingSensor": Example(
        build=lambda: BearingSensor(
            RANGE_BEARING_LANDMARKS, sensor_offset=(0.5, 0.25), learn_sensor_offset=True
        ),
        state=lambda: vec(1.0, 1.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=bearing_hand,
        partner=planar_motion,
    ),
    "IMU": Example(
        build=lambda: IMU(
            imu_rotation=LEVEL_IMU_ROTATION, lever_arm=(0.1, 0.0, 0.0), learn_lever_arm=True
        ),
        state=imu_state,
        control=lambda: vec(G, 0.0, 0.0, 0.0),
        hand=imu_hand,
        partner=biased_quadrotor,
    ),
    "LandmarkPositionSensor": Example(
        build=lambda: LandmarkPositionSensor(
            [[1.0, 5.0, 3.0], [0.0, 2.0, 4.0]], POSITION_EXTRINSIC, learn_extrinsic=True
        ),
        state=lambda: pose(rotvec(0.1, -0.2, 1.5), (1.0, 2.0, 3.0)),
        control=lambda: vec(0.5, 0.0, 0.0, 0.0, 0.0, 0.1),
        hand=landmark_position_hand,
        partner=pose_motion,
    ),
    "LinearObservation": Example(
        build=lambda: LinearObservation([[1.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 2.0]]),
        state=lambda: vec(1.0, 2.0, 0.5, -0.3),
        control=lambda: vec(0.0),
        hand=linear_observation_hand,
        partner=lambda space: ConstantVelocity(2),
    ),
    "PinholeDepthCamera": Example(
        build=lambda: PinholeDepthCamera(
            CAMERA_LANDMARKS,
            dict(INTRINSICS),
            CAMERA_EXTRINSIC,
            learn_intrinsics=True,
            learn_skew=True,
            learn_extrinsic=True,
        ),
        state=lambda: vec(1.0, 2.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=depth_camera_hand,
        partner=planar_motion,
        spread=0.05,
    ),
    "PositionSensor": Example(
        build=lambda: PositionSensor((0.5, -0.25, 1.0), learn_lever_arm=True),
        state=lambda: pose(rotvec(0.3, -0.2, 0.5), (1.0, 2.0, 3.0)),
        control=lambda: vec(0.5, 0.0, 0.0, 0.0, 0.0, 0.1),
        hand=position_hand,
        partner=pose_motion,
    ),
    "RadialPinholeCamera": Example(
        build=lambda: RadialPinholeCamera(
            CAMERA_LANDMARKS,
            dict(INTRINSICS),
            DISTORTION,
            CAMERA_EXTRINSIC,
            learn_distortion=True,
            learn_intrinsics=True,
            learn_skew=True,
            learn_extrinsic=True,
        ),
        state=lambda: pose(RZ90, (1.0, 2.0, 0.0)),
        control=lambda: vec(0.5, 0.0, 0.0, 0.0, 0.0, 0.1),
        hand=radial_hand,
        partner=pose_motion,
        spread=0.05,
    ),
    "RangeAzimuthElevationLidar": Example(
        build=lambda: RangeAzimuthElevationLidar(
            LIDAR_LANDMARKS, LIDAR_EXTRINSIC, learn_extrinsic=True
        ),
        state=lambda: vec(1.0, 2.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=lidar_hand,
        partner=planar_motion,
    ),
    "RangeAzimuthLidar": Example(
        build=lambda: RangeAzimuthLidar(SCANNER_LANDMARKS, LIDAR_EXTRINSIC, learn_extrinsic=True),
        state=lambda: vec(1.0, 2.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=scanner_hand,
        partner=planar_motion,
    ),
    "RangeBearingSensor": Example(
        build=lambda: RangeBearingSensor(
            RANGE_BEARING_LANDMARKS, sensor_offset=(0.5, 0.25), learn_sensor_offset=True
        ),
        state=lambda: vec(1.0, 1.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=range_bearing_hand,
        partner=planar_motion,
    ),
    "RangeSensor": Example(
        build=lambda: RangeSensor(
            RANGE_BEARING_LANDMARKS, sensor_offset=(0.5, 0.25), learn_sensor_offset=True
        ),
        state=lambda: vec(1.0, 1.0, math.pi / 2),
        control=lambda: vec(0.5, 0.1),
        hand=range_hand,
        partner=planar_motion,
    ),
    "StereoCamera": Example(
        build=lambda: StereoCamera(
            CAMERA_LANDMARKS,
            dict(INTRINSICS),
            0.2,
            CAMERA_EXTRINSIC,
            learn_baseline=True,
            learn_intrinsics=True,
            learn_skew=True,
            learn_extrinsic=True,
        ),
        state=lambda: pose(RZ90, (1.0, 2.0, 0.0)),
        control=lambda: vec(0.5, 0.0, 0.0, 0.0, 0.0, 0.1),
        hand=stereo_hand,
        partner=pose_motion,
        spread=0.05,
    ),
}
