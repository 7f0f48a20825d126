"""Quadrotor dynamics with world-frame position p and velocity v.

State x = (p, R, v, ω) in ``ProductSpace([("p", ℝ³), ("R", SO3Space()), ("v", ℝ³),
("omega", ℝ³)])`` (18 entries: p, R row-major, v, ω; tangent 12: δp, δφ, δv, δω) with
world-frame position p and velocity v (z-up world), body-to-world rotation R and body
angular rate ω. Control u = (ρ, τ) (4 entries): collective thrust ρ (N, along the body
z axis) and body torque τ ∈ ℝ³ (N·m). Continuous dynamics with mass m, gravity g and
inertia J:

    ṗ = v,    v̇ = −g e₃ + (ρ / m) R e₃,    Ṙ = R ω^,    J ω̇ = −ω × Jω + τ.

(With a body-frame velocity the same system reads ṗ = R v_b,
m v̇_b = −ω × m v_b + ρ e₃ − m g Rᵀ e₃, since v = R v_b.)

Discretisation over a step τ_s (zero-order hold: R, ω, ρ, τ held at their values at the
start of the step — explicit, so one step of the analytic Jacobian is exact):

    a  = −g e₃ + (ρ / m) R e₃
    p⁺ = p + τ_s v + ½ τ_s² a        (exact for the constant a of the step)
    v⁺ = v + τ_s a
    R⁺ = R exp(τ_s ω^)                (exact for the constant ω of the step)
    ω⁺ = ω + τ_s J⁻¹(τ − ω × Jω)     (explicit Euler)

so a free fall (ρ = 0) from rest gives p_z(t) = p_z(0) − g t²/2 exactly at every step.

With ``acceleration_state=True`` the state carries a fifth component ``a`` ∈ ℝ³ (21
entries, tangent 15): the world-frame acceleration at the END of the step, with the
thrust of the step still held (zero-order hold),

    a⁺ = −g e₃ + (ρ / m) R⁺ e₃,

which an accelerometer sampled at t_{k+1} measures (:class:`~torchekf.models.imu.IMU`
reads it: R⁺ᵀ(a⁺ + g e₃) = (ρ / m) e₃, the thrust's specific force). a⁺ is a function
of the rest of the state and the control, so its column of F is zero.

Jacobian (right perturbation on R, additive on p, v, ω; :meth:`QuadrotorDynamics.jacobian`
is analytic and equals the generic autodiff path of :class:`MotionModel`). With
c = ρ / m and R exp(δφ^) e₃ ≈ R e₃ − R e₃^ δφ:

    ∂p⁺/∂(δp, δφ, δv) = (I, −½ τ_s² c R e₃^, τ_s I)
    ∂v⁺/∂(δφ, δv)     = (−τ_s c R e₃^, I)
    ∂φ⁺/∂(δφ, δω)     = (exp(−τ_s ω^), τ_s J_r(τ_s ω))
    ∂ω⁺/∂δω           = I − τ_s J⁻¹(ω^ J − (Jω)^)
    ∂a⁺/∂(δφ, δω)     = (−c R (E e₃)^, −τ_s c R⁺ e₃^ J_r(τ_s ω)),   E = exp(τ_s ω^)

and the control Jacobian G = ∂x⁺/∂u: ∂p⁺/∂ρ = ½ τ_s² R e₃ / m, ∂v⁺/∂ρ = τ_s R e₃ / m,
∂a⁺/∂ρ = R⁺ e₃ / m, ∂ω⁺/∂τ = τ_s J⁻¹ (R does not depend on u).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchekf.lie import so3
from torchekf.lie_spaces import ProductSpace, SO3Space
from torchekf.manifolds import VectorSpace
from torchekf.models.base import MotionModel
from torchekf.parameters import Calibration, Positive, register_value

__all__ = ["QuadrotorDynamics", "quadrotor_state_space"]

QUADROTOR_TANGENT_NAMES = (
    "p_x",
    "p_y",
    "p_z",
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


ACCELERATION_TANGENT_NAMES = ("a_x", "a_y", "a_z")


def quadrotor_state_space(acceleration_state: bool = False) -> ProductSpace:
    """``ProductSpace([("p", ℝ³), ("R", SO3Space()), ("v", ℝ³), ("omega", ℝ³)])``.

    Args:
        acceleration_state: append ``("a", ℝ³)``, the world-frame acceleration.
    """
    v3 = VectorSpace(3)
    parts = [("p", v3), ("R", SO3Space()), ("v", v3), ("omega", v3)]
    if acceleration_state:
        parts.append(("a", v3))
    return ProductSpace(parts)


def positive_scalar(value, name: str) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.ndim != 0 or not torch.isfinite(t) or t <= 0:
        raise ValueError(f"{name} must be a finite positive scalar, got {value!r}")
    return t.clone()


def inertia_tensor(value) -> Tensor:
    """A moment of inertia as its diagonal ``(3,)`` or a full SPD ``(3, 3)`` tensor."""
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.shape == (3,):
        if not (torch.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"a diagonal inertia must be finite and positive, got {t.tolist()}")
        return t.clone()
    if t.shape == (3, 3):
        if not torch.isfinite(t).all() or not torch.allclose(t, t.mT):
            raise ValueError("a full inertia must be a finite symmetric (3, 3) matrix")
        if torch.linalg.eigvalsh(t).min() <= 0:
            raise ValueError("a full inertia must be positive definite")
        return t.clone()
    raise ValueError(f"inertia must have shape (3,) or (3, 3), got {tuple(t.shape)}")


class _MassInertia(nn.Module):
    """Mass m and inertia J, optionally learnable (stored as log m and log diag J)."""

    def _set_mass_inertia(self, mass, inertia, learn_mass: bool, learn_inertia: bool) -> None:
        self.learn_mass = bool(learn_mass)
        self.learn_inertia = bool(learn_inertia)
        log_m = Positive().raw(positive_scalar(mass, "mass"))
        register_value(self, "log_mass", log_m, self.learn_mass)
        J = inertia_tensor(inertia)
        self.diagonal_inertia = J.ndim == 1
        if self.diagonal_inertia:
            register_value(self, "log_inertia", Positive().raw(J), self.learn_inertia)
        else:
            if self.learn_inertia:
                raise ValueError("learn_inertia needs a diagonal inertia (3,)")
            self.register_buffer("full_inertia", J)

    @property
    def mass(self) -> Tensor:
        """m (scalar)."""
        return Positive()(self.log_mass)

    @property
    def inertia(self) -> Tensor:
        """J ``(3, 3)``."""
        if self.diagonal_inertia:
            return torch.diag_embed(torch.exp(self.log_inertia))
        return self.full_inertia

    def inertia_inverse(self) -> Tensor:
        """J⁻¹ ``(3, 3)``."""
        if self.diagonal_inertia:
            return torch.diag_embed(torch.exp(-self.log_inertia))
        # J is symmetric positive definite (checked at construction): a Cholesky solve.
        eye = torch.eye(3, dtype=self.full_inertia.dtype, device=self.full_inertia.device)
        return torch.cholesky_solve(eye, torch.linalg.cholesky(self.full_inertia))

    def calibration(self) -> list[Calibration]:
        """m (kg) and the diagonal of J (kg m²; a full J is a fixed constructor value)."""
        out = [Calibration("mass", self.mass, "kg", self.learn_mass, arg="mass")]
        if self.diagonal_inertia:
            inertia = Positive()(self.log_inertia)
            out.append(
                Calibration(
                    "inertia",
                    inertia,
                    "kg m^2",
                    self.learn_inertia,
                    ("xx", "yy", "zz"),
                    arg="inertia",
                )
            )
        return out


def _check(t: Tensor, size: int, name: str, what: str) -> None:
    if not isinstance(t, Tensor) or t.shape[-1:] != (size,):
        shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"{name} must have shape (*B, {size}) ({what}), got {shape}")


class QuadrotorDynamics(_MassInertia, MotionModel):
    """Quadrotor rigid-body dynamics with thrust and torque inputs (module docstring).

    Args:
        mass: m > 0 (kg).
        inertia: J as its diagonal ``(3,)`` or a full SPD ``(3, 3)`` (kg·m²).
        gravity: g (m/s², default 9.81), acting along −e₃ of the z-up world.
        learn_mass: make m learnable (stored as ``log_mass``).
        learn_inertia: make diag J learnable (stored as ``log_inertia``; diagonal J only).
        acceleration_state: carry the acceleration ``a`` as a state (module docstring).

    State ``(*B, 18)`` = (p, R row-major, v, ω), or ``(*B, 21)`` with a; control
    ``(*B, 4)`` = (ρ, τ).
    """

    def __init__(
        self,
        mass: float = 1.0,
        inertia=(0.01, 0.01, 0.02),
        gravity: float = 9.81,
        learn_mass: bool = False,
        learn_inertia: bool = False,
        acceleration_state: bool = False,
    ) -> None:
        super().__init__()
        self.acceleration_state = bool(acceleration_state)
        self.state_space = quadrotor_state_space(self.acceleration_state)
        self.control_dim = 4
        self.tangent_names = QUADROTOR_TANGENT_NAMES + (
            ACCELERATION_TANGENT_NAMES if self.acceleration_state else ()
        )
        self.position_indices = (0, 1, 2)
        self.gravity = float(positive_scalar(gravity, "gravity"))
        self._set_mass_inertia(mass, inertia, learn_mass, learn_inertia)

    def _parts(self, state: Tensor, control: Tensor):
        n = self.state_space.dim
        parts = "(p, R row-major, v, ω, a)" if self.acceleration_state else "(p, R row-major, v, ω)"
        _check(state, n, "state", parts)
        _check(control, 4, "control", "(thrust ρ, torque τ)")
        batch = torch.broadcast_shapes(state.shape[:-1], control.shape[:-1])
        state = state.expand(*batch, n)
        control = control.expand(*batch, 4)
        p, r, v, w = state[..., :3], state[..., 3:12], state[..., 12:15], state[..., 15:18]
        R = r.reshape(*batch, 3, 3)
        return batch, p, R, v, w, control[..., 0], control[..., 1:]

    def _accel(self, R: Tensor, rho: Tensor) -> tuple[Tensor, Tensor]:
        """(a (*B, 3), thrust direction R e₃ (*B, 3))."""
        z_body = R[..., :, 2]
        a = (rho / self.mass)[..., None] * z_body
        a = a - self.gravity * torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype, device=a.device)
        return a, z_body

    def _angular_accel(self, w: Tensor, torque: Tensor) -> Tensor:
        J = self.inertia.to(w.dtype)
        Jw = (J @ w[..., None])[..., 0]
        rhs = torque - torch.linalg.cross(w, Jw)
        return (self.inertia_inverse().to(w.dtype) @ rhs[..., None])[..., 0]

    def _step(self, state: Tensor, control: Tensor, dt: float):
        """x⁺ and the terms its Jacobians reuse: (x⁺, parts, E = exp(τ_s ω^), R⁺)."""
        parts = self._parts(state, control)
        batch, p, R, v, w, rho, torque = parts
        a, _ = self._accel(R, rho)
        E = so3.exp(dt * w)
        R_next = R @ E
        out = [
            p + dt * v + 0.5 * dt * dt * a,
            R_next.reshape(*batch, 9),
            v + dt * a,
            w + dt * self._angular_accel(w, torque),
        ]
        if self.acceleration_state:
            out.append(self._accel(R_next, rho)[0])
        return torch.cat(out, -1), parts, E, R_next

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """x⁺. Args: state ``(*B, n)``, control ``(*B, 4)``, dt τ_s. Returns ``(*B, n)``.

        n = 18, or 21 with ``acceleration_state``.
        """
        return self._step(state, control, dt)[0]

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """``(x⁺ (*B, n), F (*B, d, d))``, analytic (module docstring); d = 12 or 15."""
        nxt, (batch, p, R, v, w, rho, torque), E, R_next = self._step(state, control, dt)
        eye = torch.eye(3, dtype=state.dtype, device=state.device).expand(*batch, 3, 3)
        c = (rho / self.mass)[..., None, None]
        e3 = torch.tensor([0.0, 0.0, 1.0], dtype=state.dtype, device=state.device)
        dadphi = -c * (R @ so3.hat(e3))
        J = self.inertia.to(state.dtype)
        Jw = (J @ w[..., None])[..., 0]
        dcross = so3.hat(w) @ J - so3.hat(Jw)
        jr = so3.right_jacobian(dt * w)
        d = self.state_space.tangent_dim
        F = state.new_zeros(*batch, d, d)
        F[..., 0:3, 0:3] = eye
        F[..., 0:3, 3:6] = 0.5 * dt * dt * dadphi
        F[..., 0:3, 6:9] = dt * eye
        F[..., 3:6, 3:6] = E.mT  # exp(−τ_s ω^)
        F[..., 3:6, 9:12] = dt * jr
        F[..., 6:9, 3:6] = dt * dadphi
        F[..., 6:9, 6:9] = eye
        F[..., 9:12, 9:12] = eye - dt * self.inertia_inverse().to(state.dtype) @ dcross
        if self.acceleration_state:
            F[..., 12:15, 3:6] = -c * (R @ so3.hat(E[..., :, 2]))
            F[..., 12:15, 9:12] = -dt * c * (R_next @ so3.hat(e3)) @ jr
        return nxt, F

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """G = ∂x⁺/∂u in the tangent at x⁺, shape ``(*B, d, 4)``."""
        batch, p, R, v, w, rho, torque = self._parts(state, control)
        z_body = R[..., :, 2] / self.mass
        G = state.new_zeros(*batch, self.state_space.tangent_dim, 4)
        G[..., 0:3, 0] = 0.5 * dt * dt * z_body
        G[..., 6:9, 0] = dt * z_body
        if self.acceleration_state:
            G[..., 12:15, 0] = (R @ so3.exp(dt * w))[..., :, 2] / self.mass
        Jinv = self.inertia_inverse().to(state.dtype)
        G[..., 9:12, 1:4] = dt * Jinv.expand(*batch, 3, 3)
        return G

    def hover_thrust(self) -> Tensor:
        """ρ = m g, the thrust that holds a level quadrotor at rest."""
        return self.mass * self.gravity
