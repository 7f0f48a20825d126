"""3-D rigid-body motion models on Lie-group state spaces (:mod:`torchekf.lie_spaces`).

Body-frame rates held constant over a step τ (exact integration, no Euler error):

* rotation kinematics   (state R ∈ SO(3), control ω ∈ ℝ³):     R⁺ = R exp(τ ω^)
* quaternion kinematics (state q wxyz, control ω ∈ ℝ³):        q⁺ = q ∘ exp([0, τ ω / 2])
* pose kinematics       (state T ∈ SE(3), control ζ = (v, ω)):  T⁺ = T exp(τ ζ^)
* SE(3) odometry        (state T, control ξ = log(ₜT_{t+1})):   T⁺ = T · ₜT_{t+1} = T exp(ξ^)

Errors are right (body-frame) perturbations, x ⊕ δ = x exp(δ) (see the state spaces).
For any step x⁺ = x · E with a fixed increment E the Jacobians follow from
``x exp(δ) E = x E · exp(Ad(E⁻¹) δ)``:

    F = ∂(x⁺ ⊖ f(x))/∂δ = Ad(E⁻¹)     — exp(−τ ω^) on SO(3), Ad(exp(−τ ζ^)) on SE(3),

and from ``exp(τ(ζ + n)) ≈ exp(τ ζ) exp(τ J_r(τ ζ) n)`` the control Jacobian (to map
control noise into the process noise, Q ≈ G Σ_u Gᵀ) is

    G = ∂ f(x, u + n) ⊖ f(x, u) / ∂n = τ J_r(τ u)     (J_r(ξ) for odometry).

Twists are ζ = (v, ω), translation first, as in :mod:`torchekf.lie.se3`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchekf.lie import quaternion, se3, so3
from torchekf.lie_spaces import QuaternionSpace, SE3Space, SO3Space
from torchekf.models.base import MotionModel

__all__ = ["RotationKinematics", "QuaternionKinematics", "PoseKinematics", "SE3Odometry"]

ROTATION_TANGENT_NAMES = ("phi_x", "phi_y", "phi_z")
POSE_TANGENT_NAMES = ("rho_x", "rho_y", "rho_z", "phi_x", "phi_y", "phi_z")


def _check_control(control: Tensor, size: int, what: str) -> None:
    if not isinstance(control, Tensor) or control.shape[-1:] != (size,):
        shape = tuple(control.shape) if isinstance(control, Tensor) else type(control).__name__
        raise ValueError(f"control must have shape (*B, {size}) ({what}), got {shape}")


def _batch(state: Tensor, control: Tensor) -> torch.Size:
    return torch.broadcast_shapes(state.shape[:-1], control.shape[:-1])


class RotationKinematics(MotionModel):
    """Orientation driven by body angular rates: R⁺ = R exp(τ ω^).

    State: R ∈ SO(3) as :class:`~torchekf.lie_spaces.SO3Space` (row-major, 9 entries);
    control: ω (rad/s, body frame), 3 entries. ``F = exp(−τ ω^)``, ``G = τ J_r(τ ω)``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.state_space = SO3Space()
        self.control_dim = 3
        self.tangent_names = ROTATION_TANGENT_NAMES

    def _increment(self, control: Tensor, dt: float) -> Tensor:
        _check_control(control, 3, "body angular rates ω")
        return so3.exp(dt * control)

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """R⁺. Args: state ``(*B, 9)``, control ``(*B, 3)``, dt τ. Returns ``(*B, 9)``."""
        return SO3Space.from_matrix(SO3Space.to_matrix(state) @ self._increment(control, dt))

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """``(R⁺ (*B, 9), F = exp(−τ ω^) (*B, 3, 3))``."""
        inc = self._increment(control, dt)
        nxt = SO3Space.from_matrix(SO3Space.to_matrix(state) @ inc)
        return nxt, inc.mT.expand(*_batch(state, control), 3, 3)

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """G = ∂R⁺/∂ω in the tangent at R⁺: ``τ J_r(τ ω)``, shape ``(*B, 3, 3)``."""
        _check_control(control, 3, "body angular rates ω")
        return (dt * so3.right_jacobian(dt * control)).expand(*_batch(state, control), 3, 3)


class QuaternionKinematics(MotionModel):
    """Orientation as a unit quaternion: q⁺ = q ∘ exp([0, τ ω / 2]).

    State: q (wxyz) in :class:`~torchekf.lie_spaces.QuaternionSpace`; control: ω (rad/s,
    body frame). The error state is the rotation vector of :class:`RotationKinematics`
    (q ⊕ φ = q ∘ exp(φ/2)), so F and G are the same: ``exp(−τ ω^)``, ``τ J_r(τ ω)``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.state_space = QuaternionSpace()
        self.control_dim = 3
        self.tangent_names = ROTATION_TANGENT_NAMES

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """q⁺. Args: state ``(*B, 4)``, control ``(*B, 3)``, dt τ. Returns ``(*B, 4)``."""
        _check_control(control, 3, "body angular rates ω")
        if state.shape[-1:] != (4,):
            raise ValueError(f"state must have shape (*B, 4) (wxyz), got {tuple(state.shape)}")
        return quaternion.multiply(state, quaternion.exp(0.5 * dt * control))

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """``(q⁺ (*B, 4), F = exp(−τ ω^) (*B, 3, 3))``."""
        nxt = self.forward(state, control, dt)
        return nxt, so3.exp(-dt * control).expand(*_batch(state, control), 3, 3)

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """G = ``τ J_r(τ ω)``, shape ``(*B, 3, 3)``."""
        _check_control(control, 3, "body angular rates ω")
        return (dt * so3.right_jacobian(dt * control)).expand(*_batch(state, control), 3, 3)


class PoseKinematics(MotionModel):
    """Pose driven by a body twist: T⁺ = T exp(τ ζ^), ζ = (v, ω).

    State: T ∈ SE(3) as :class:`~torchekf.lie_spaces.SE3Space` (``[R | p]`` row-major,
    12 entries); control: ζ = (v (m/s), ω (rad/s)) in the body frame, 6 entries.
    ``F = Ad(exp(−τ ζ^))``, ``G = τ J_r(τ ζ)``. With ζ = (v, 0, 0, 0, 0, ω) it is the
    exact differential-drive step embedded in SE(3).

    ``position_indices`` are the tangent ρ components: the body-frame translation error,
    whose norm equals the world position error where the rotation error is 0.
    """

    _control_what = "a body twist (v, ω)"

    def __init__(self) -> None:
        super().__init__()
        self.state_space = SE3Space()
        self.control_dim = 6
        self.tangent_names = POSE_TANGENT_NAMES
        self.position_indices = (0, 1, 2)

    def _scale(self, dt: float | None) -> float:
        """ξ = scale · u: τ for a twist (a rate)."""
        return dt

    def forward(self, state: Tensor, control: Tensor, dt: float | None = None) -> Tensor:
        """T⁺. Args: state ``(*B, 12)``, control ``(*B, 6)``, dt τ. Returns ``(*B, 12)``."""
        return self.jacobian(state, control, dt)[0]

    def jacobian(
        self, state: Tensor, control: Tensor, dt: float | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(T⁺ (*B, 12), F = Ad(exp(−ξ^)) (*B, 6, 6))``, ξ = τ ζ (or the odometry ξ)."""
        _check_control(control, 6, self._control_what)
        inc = se3.exp(self._scale(dt) * control)
        top = SE3Space.to_matrix(state)[..., :3, :] @ inc
        jac = se3.adjoint(se3.inverse(inc)).expand(*_batch(state, control), 6, 6)
        return top.reshape(*top.shape[:-2], 12), jac

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float | None = None) -> Tensor:
        """G = ∂T⁺/∂u in the tangent at T⁺: ``s J_r(s u)`` (s = τ, or 1 for odometry),
        shape ``(*B, 6, 6)``."""
        _check_control(control, 6, self._control_what)
        scale = self._scale(dt)
        jac = scale * se3.right_jacobian(scale * control)
        return jac.expand(*_batch(state, control), 6, 6)


class SE3Odometry(PoseKinematics):
    """Odometry motion model x_{t+1} = x_t · u_t = T_t · ₜT_{t+1}.

    State: T ∈ SE(3) as :class:`~torchekf.lie_spaces.SE3Space`. The control is the
    measured relative pose ₜT_{t+1} (body frame t → t+1) given as its 6-vector twist
    ξ = log(ₜT_{t+1}) = (v, ω) — a flat vector that can carry additive noise; build it
    with :meth:`control_from_poses` or ``torchekf.lie.se3.log`` of a 4×4 relative pose.
    ``dt`` is ignored (u is a displacement, not a rate). ``F = Ad(u⁻¹)``, ``G = J_r(ξ)``.
    """

    _control_what = "the twist log(ₜT_{t+1}) = (v, ω)"

    def _scale(self, dt: float | None) -> float:
        return 1.0

    @staticmethod
    def control_from_poses(pose: Tensor, next_pose: Tensor) -> Tensor:
        """ξ = log(T_t⁻¹ T_{t+1}) of two SE3Space points ``(*B, 12)``. Returns ``(*B, 6)``.

        Exact inverse of :meth:`forward` while the relative rotation is below π.
        """
        return SE3Space().local(pose, next_pose)
