"""Differential-drive ground robot on flat ground, state (x, y, θ).

Controls are either body velocities (v, ω) or wheel speeds (v_L, v_R) with axle length
ℓ: v = (v_R + v_L)/2, ω = (v_R − v_L)/ℓ (the inverse of v_R = ω(r + ℓ/2),
v_L = ω(r − ℓ/2) with v = ω r).

Integration over a step τ with constant (v, ω):

* Euler:  x⁺ = x + τ v cos θ,  y⁺ = y + τ v sin θ,  θ⁺ = θ + τ ω
* exact:  x⁺ = x + τ v sinc(ωτ/2) cos(θ + ωτ/2),  y⁺ = y + τ v sinc(ωτ/2) sin(θ + ωτ/2),
          θ⁺ = θ + τ ω,   with sinc(a) = sin(a)/a (→ 1 at a = 0, safe as ω → 0).

θ is wrapped to (−π, π].
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchekf.frames import PLANAR_POSE
from torchekf.models.base import MotionModel
from torchekf.parameters import Calibration, Positive, positive_float, register_value

__all__ = ["DifferentialDrive", "planar_step", "planar_step_jacobian", "sinc"]


def sinc(a: Tensor) -> Tensor:
    """sin(a)/a with the limit 1 at a = 0 (finite value and gradient there).

    Args:
        a: any shape ``(*)``.
    """
    return torch.sinc(a / torch.pi)


def _dsinc(a: Tensor) -> Tensor:
    """d sinc(a)/da = (a cos a − sin a)/a², with the series −a/3 + a³/30 near 0."""
    small = a.abs() < 1e-4
    safe = torch.where(small, torch.ones_like(a), a)
    exact = (safe * torch.cos(safe) - torch.sin(safe)) / safe**2
    return torch.where(small, -a / 3.0 + a**3 / 30.0, exact)


def planar_step(
    pose: Tensor, v: Tensor, omega: Tensor, dt: float, integration: str = "exact"
) -> Tensor:
    """One unicycle step of a planar pose (see the module docstring).

    Args:
        pose: (x, y, θ), shape ``(*B, 3)``.
        v: linear speed ``(*B,)``.
        omega: yaw rate ``(*B,)``.
        dt: τ.
        integration: ``"exact"`` or ``"euler"``.

    Returns:
        The next pose ``(*B, 3)`` with θ wrapped.
    """
    theta = pose[..., 2]
    if integration == "exact":
        half = 0.5 * omega * dt
        dist = dt * v * sinc(half)
        heading = theta + half
    else:
        dist = dt * v
        heading = theta
    delta = torch.stack((dist * torch.cos(heading), dist * torch.sin(heading), dt * omega), -1)
    return PLANAR_POSE.retract(pose, delta)


def planar_step_jacobian(
    pose: Tensor, v: Tensor, omega: Tensor, dt: float, integration: str = "exact"
) -> tuple[Tensor, Tensor, Tensor]:
    """Jacobians of :func:`planar_step`.

    Args:
        pose: ``(*B, 3)``. v, omega: ``(*B,)``. dt: τ. integration: as in planar_step.

    Returns:
        ``(F (*B, 3, 3), ∂x⁺/∂v (*B, 3), ∂x⁺/∂ω (*B, 3))``.
    """
    theta = pose[..., 2]
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    if integration == "exact":
        half = 0.5 * omega * dt
        s = sinc(half)
        heading = theta + half
        dist = dt * v * s
        ddist_dw = dt * v * _dsinc(half) * 0.5 * dt
        dheading_dw = 0.5 * dt * one
    else:
        s = one
        heading = theta
        dist = dt * v
        ddist_dw = zero
        dheading_dw = zero
    c, sn = torch.cos(heading), torch.sin(heading)
    jac_state = torch.stack(
        (
            torch.stack((one, zero, -dist * sn), -1),
            torch.stack((zero, one, dist * c), -1),
            torch.stack((zero, zero, one), -1),
        ),
        -2,
    )
    d_v = torch.stack((dt * s * c, dt * s * sn, zero), -1)
    d_w = torch.stack(
        (ddist_dw * c - dist * sn * dheading_dw, ddist_dw * sn + dist * c * dheading_dw, dt * one),
        -1,
    )
    return jac_state, d_v, d_w


class DifferentialDrive(MotionModel):
    """Differential-drive motion model (see the module docstring).

    Args:
        integration: ``"exact"`` (default) or ``"euler"``.
        control: ``"velocity"`` for u = (v, ω) or ``"wheel_speeds"`` for u = (v_L, v_R).
        axle_length: ℓ > 0 in meters (needed for ``"wheel_speeds"``).
        learn_axle_length: make ℓ a learnable parameter (stored as log ℓ).
    """

    def __init__(
        self,
        integration: str = "exact",
        control: str = "velocity",
        axle_length: float | None = None,
        learn_axle_length: bool = False,
    ) -> None:
        super().__init__()
        if integration not in ("exact", "euler"):
            raise ValueError(f"integration must be 'exact' or 'euler', got {integration!r}")
        if control not in ("velocity", "wheel_speeds"):
            raise ValueError(f"control must be 'velocity' or 'wheel_speeds', got {control!r}")
        if control == "wheel_speeds" and axle_length is None:
            raise ValueError("axle_length must be > 0 with control='wheel_speeds', got None")
        self.integration = integration
        self.control = control
        self.learn_axle_length = bool(learn_axle_length)
        self.state_space = PLANAR_POSE
        self.control_dim = 2
        self.tangent_names = ("x", "y", "theta")
        self.position_indices = (0, 1)
        if axle_length is not None:
            axle = torch.tensor(positive_float(axle_length, "axle_length", "meters"))
            register_value(self, "log_axle_length", Positive().raw(axle), self.learn_axle_length)
        else:
            self.log_axle_length = None

    @property
    def axle_length(self) -> Tensor | None:
        """ℓ (0-d tensor) or None."""
        return None if self.log_axle_length is None else Positive()(self.log_axle_length)

    def calibration(self) -> list[Calibration]:
        if self.axle_length is None:
            return []
        return [
            Calibration(
                "axle_length", self.axle_length, "m", self.learn_axle_length, arg="axle_length"
            )
        ]

    def body_velocity(self, control: Tensor) -> tuple[Tensor, Tensor]:
        """(v, ω) from the control. Args: control ``(*B, 2)``. Returns two ``(*B,)``."""
        if self.control == "velocity":
            return control[..., 0], control[..., 1]
        left, right = control[..., 0], control[..., 1]
        return 0.5 * (left + right), (right - left) / self.axle_length

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        v, omega = self.body_velocity(control)
        return planar_step(state, v, omega, dt, self.integration)

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        v, omega = self.body_velocity(control)
        jac, _, _ = planar_step_jacobian(state, v, omega, dt, self.integration)
        return planar_step(state, v, omega, dt, self.integration), jac
