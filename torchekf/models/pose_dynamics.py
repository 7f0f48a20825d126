"""Rigid-body pose dynamics on SE(3): a body twist driven by a body wrench.

State x = (T, ζ) in ``ProductSpace([("T", SE3Space()), ("zeta", ℝ⁶)])`` (18 entries:
T's ``[R | p]`` row-major, then ζ = (v, ω), the body twist; tangent 12: the SE(3) right
perturbation ξ = (ρ, φ), then δζ). Control: the body wrench w = (f, τ) (6 entries, force
then torque, body coordinates). With the generalised mass M = diag(m I, J):

    Ṫ = T ζ^,        M ζ̇ = ad(ζ)ᵀ M ζ + w,      ad(ζ) = ζ⋏ = [[ω^, v^], [0, ω^]]

(``ad`` is :func:`torchekf.lie.se3.curly_hat`). Derivation of the sign: ad(ζ)ᵀ =
[[ω^ᵀ, 0], [v^ᵀ, ω^ᵀ]] = [[−ω^, 0], [−v^, −ω^]], so with M ζ = (m v, Jω)

    ad(ζ)ᵀ M ζ = (−m ω × v,  −m v × v − ω × Jω) = (−m ω × v,  −ω × Jω),

i.e. m v̇ = −m ω × v + f = m v × ω + f and J ω̇ = −ω × Jω + τ — exactly the Newton–Euler
body equations m(v̇ + ω × v) = f, J ω̇ + ω × Jω = τ. It needs the TRANSPOSE of the curly
hat: ad(ζ) M ζ without it would flip both signs.

Discretisation over a step τ_s (ζ and w held over the step):

    T⁺ = T exp(τ_s ζ^),      ζ⁺ = ζ + τ_s M⁻¹(ad(ζ)ᵀ M ζ + w)   (explicit Euler on ζ)

Analytic Jacobian (checked against the generic autodiff path and central differences):

    ∂ξ⁺/∂ξ = Ad(exp(−τ_s ζ^)),    ∂ξ⁺/∂δζ = τ_s J_r(τ_s ζ),    ∂ζ⁺/∂ξ = 0,
    ∂ζ⁺/∂δζ = I + τ_s M⁻¹(ad(ζ)ᵀ M + D(M ζ)),   D(y₁, y₂) = [[0, y₁^], [y₁^, y₂^]]

(D is ∂(ad(ζ)ᵀ y)/∂ζ at fixed y: ad(ζ)ᵀ y = (y₁ × ω, y₁ × v + y₂ × ω)). Control
Jacobian: ∂ζ⁺/∂w = τ_s M⁻¹, T⁺ does not depend on w.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchekf.lie import se3, so3
from torchekf.lie_spaces import ProductSpace, SE3Space
from torchekf.manifolds import VectorSpace
from torchekf.models.base import MotionModel
from torchekf.models.quadrotor import _check, _MassInertia

__all__ = ["RigidBodyDynamics", "rigid_body_state_space"]

RIGID_BODY_TANGENT_NAMES = (
    "rho_x",
    "rho_y",
    "rho_z",
    "phi_x",
    "phi_y",
    "phi_z",
    "v_x",
    "v_y",
    "v_z",
    "omega_x",
    "omega_y",
    "omega_z",
)


def rigid_body_state_space() -> ProductSpace:
    """``ProductSpace([("T", SE3Space()), ("zeta", VectorSpace(6))])``."""
    return ProductSpace([("T", SE3Space()), ("zeta", VectorSpace(6))])


class RigidBodyDynamics(_MassInertia, MotionModel):
    """Newton–Euler rigid body driven by a body wrench (module docstring).

    Args:
        mass: m > 0 (kg).
        inertia: J as its diagonal ``(3,)`` or a full SPD ``(3, 3)`` (kg·m²).
        learn_mass: make m learnable (stored as ``log_mass``).
        learn_inertia: make diag J learnable (stored as ``log_inertia``; diagonal J only).

    State ``(*B, 18)`` = (T ``[R | p]`` row-major, v, ω); control ``(*B, 6)`` = (f, τ).
    No gravity term: add m g Rᵀ(−e₃) to f for a body under gravity.
    """

    def __init__(
        self,
        mass: float = 1.0,
        inertia=(0.1, 0.1, 0.1),
        learn_mass: bool = False,
        learn_inertia: bool = False,
    ) -> None:
        super().__init__()
        self.state_space = rigid_body_state_space()
        self.control_dim = 6
        self.tangent_names = RIGID_BODY_TANGENT_NAMES
        self.position_indices = (0, 1, 2)
        self._set_mass_inertia(mass, inertia, learn_mass, learn_inertia)

    def _parts(self, state: Tensor, control: Tensor):
        _check(state, 18, "state", "(T [R | p] row-major, ζ = (v, ω))")
        _check(control, 6, "control", "a body wrench (f, τ)")
        batch = torch.broadcast_shapes(state.shape[:-1], control.shape[:-1])
        state = state.expand(*batch, 18)
        return batch, state[..., :12], state[..., 12:], control.expand(*batch, 6)

    def generalized_mass(self, dtype: torch.dtype | None = None) -> Tensor:
        """M = diag(m I, J), shape ``(6, 6)``."""
        J = self.inertia
        dtype = dtype or J.dtype
        M = torch.zeros(6, 6, dtype=dtype, device=J.device)
        M[:3, :3] = self.mass.to(dtype) * torch.eye(3, dtype=dtype, device=J.device)
        M[3:, 3:] = J.to(dtype)
        return M

    def _mass_inverse(self, dtype: torch.dtype) -> Tensor:
        Minv = torch.zeros(6, 6, dtype=dtype, device=self.log_mass.device)
        Minv[:3, :3] = torch.eye(3, dtype=dtype, device=Minv.device) / self.mass.to(dtype)
        Minv[3:, 3:] = self.inertia_inverse().to(dtype)
        return Minv

    def acceleration(self, zeta: Tensor, wrench: Tensor) -> Tensor:
        """ζ̇ = M⁻¹(ad(ζ)ᵀ M ζ + w). Args: ζ ``(*B, 6)``, w ``(*B, 6)``. Returns ``(*B, 6)``."""
        M = self.generalized_mass(zeta.dtype)
        Mz = (M @ zeta[..., None])[..., 0]
        rhs = (se3.curly_hat(zeta).mT @ Mz[..., None])[..., 0] + wrench
        return (self._mass_inverse(zeta.dtype) @ rhs[..., None])[..., 0]

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """x⁺. Args: state ``(*B, 18)``, control ``(*B, 6)``, dt τ_s. Returns ``(*B, 18)``."""
        batch, pose, zeta, wrench = self._parts(state, control)
        top = pose.reshape(*batch, 3, 4) @ se3.exp(dt * zeta)
        zeta_next = zeta + dt * self.acceleration(zeta, wrench)
        return torch.cat((top.reshape(*batch, 12), zeta_next), -1)

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """``(x⁺ (*B, 18), F (*B, 12, 12))``, analytic (module docstring)."""
        nxt = self.forward(state, control, dt)
        batch, pose, zeta, wrench = self._parts(state, control)
        M = self.generalized_mass(state.dtype)
        Mz = (M @ zeta[..., None])[..., 0]
        y1, y2 = so3.hat(Mz[..., :3]), so3.hat(Mz[..., 3:])
        D = state.new_zeros(*batch, 6, 6)
        D[..., :3, 3:] = y1
        D[..., 3:, :3] = y1
        D[..., 3:, 3:] = y2
        dacc = self._mass_inverse(state.dtype) @ (se3.curly_hat(zeta).mT @ M + D)
        F = state.new_zeros(*batch, 12, 12)
        F[..., :6, :6] = se3.adjoint(se3.exp(-dt * zeta))
        F[..., :6, 6:] = dt * se3.right_jacobian(dt * zeta)
        F[..., 6:, 6:] = torch.eye(6, dtype=state.dtype, device=state.device) + dt * dacc
        return nxt, F

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """G = ∂x⁺/∂w in the tangent at x⁺, shape ``(*B, 12, 6)``."""
        batch, _, _, _ = self._parts(state, control)
        G = state.new_zeros(*batch, 12, 6)
        G[..., 6:, :] = dt * self._mass_inverse(state.dtype)
        return G
