"""Differential drive driven by wheel-encoder tick counts.

The control of a step is the pair of tick counts u = (n_L, n_R) counted during that
step. With wheel diameter D, N ticks per revolution and axle length ℓ:

    meters per tick  k = π D / N
    wheel distances  d_L = k n_L,  d_R = k n_R
    body velocity    v = (d_L + d_R) / (2τ),  ω = (d_R − d_L) / (ℓ τ)

and the pose follows the unicycle step of :mod:`torchekf.models.diffdrive` (exact by
default, Euler on request). τv and τω do not depend on τ, so neither does the step.

A wheel with z ticks of 360 per revolution moves π d z / 360; the body moves by the mean
of the two wheel distances.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchekf.frames import PLANAR_POSE
from torchekf.models.base import MotionModel
from torchekf.models.diffdrive import planar_step, planar_step_jacobian
from torchekf.parameters import Calibration, Positive, positive_float, register_value

__all__ = ["EncoderDifferentialDrive"]


class EncoderDifferentialDrive(MotionModel):
    """Differential drive with u = (n_L, n_R), the wheel-encoder ticks of one step.

    Args:
        wheel_diameter: D > 0 in meters.
        axle_length: ℓ > 0 in meters (distance between the wheels).
        ticks_per_revolution: N > 0 (fixed; a float is allowed for geared encoders).
        integration: ``"exact"`` (default) or ``"euler"``.
        learn_wheel_diameter: make D learnable (stored as log D).
        learn_axle_length: make ℓ learnable (stored as log ℓ).
    """

    def __init__(
        self,
        wheel_diameter: float,
        axle_length: float,
        ticks_per_revolution: float = 360,
        integration: str = "exact",
        learn_wheel_diameter: bool = False,
        learn_axle_length: bool = False,
    ) -> None:
        super().__init__()
        wheel_diameter = positive_float(wheel_diameter, "wheel_diameter", "meters")
        axle_length = positive_float(axle_length, "axle_length", "meters")
        ticks = positive_float(ticks_per_revolution, "ticks_per_revolution")
        if integration not in ("exact", "euler"):
            raise ValueError(f"integration must be 'exact' or 'euler', got {integration!r}")
        self.ticks_per_revolution = ticks
        self.integration = integration
        self.learn_wheel_diameter = bool(learn_wheel_diameter)
        self.learn_axle_length = bool(learn_axle_length)
        self.state_space = PLANAR_POSE
        self.control_dim = 2
        self.tangent_names = ("x", "y", "theta")
        self.position_indices = (0, 1)
        for name, value, learn in (
            ("log_wheel_diameter", wheel_diameter, self.learn_wheel_diameter),
            ("log_axle_length", axle_length, self.learn_axle_length),
        ):
            register_value(self, name, Positive().raw(torch.tensor(value)), learn)

    @property
    def wheel_diameter(self) -> Tensor:
        """D (0-d tensor)."""
        return Positive()(self.log_wheel_diameter)

    @property
    def axle_length(self) -> Tensor:
        """ℓ (0-d tensor)."""
        return Positive()(self.log_axle_length)

    @property
    def meters_per_tick(self) -> Tensor:
        """k = π D / N (0-d tensor)."""
        return math.pi * self.wheel_diameter / self.ticks_per_revolution

    def wheel_distances(self, control: Tensor) -> tuple[Tensor, Tensor]:
        """(d_L, d_R) = k (n_L, n_R). Args: control ``(*B, 2)``. Returns two ``(*B,)``."""
        k = self.meters_per_tick
        return k * control[..., 0], k * control[..., 1]

    def body_velocity(self, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """(v, ω) over the step. Args: control ``(*B, 2)``, dt τ. Returns two ``(*B,)``."""
        left, right = self.wheel_distances(control)
        return (left + right) / (2.0 * dt), (right - left) / (self.axle_length * dt)

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        v, omega = self.body_velocity(control, dt)
        return planar_step(state, v, omega, dt, self.integration)

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        v, omega = self.body_velocity(control, dt)
        jac, _, _ = planar_step_jacobian(state, v, omega, dt, self.integration)
        return planar_step(state, v, omega, dt, self.integration), jac

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """∂x_{t+1}/∂(n_L, n_R), e.g. to map tick noise into the process noise.

        ∂v/∂n_{L,R} = k/(2τ),  ∂ω/∂n_L = −k/(ℓτ),  ∂ω/∂n_R = k/(ℓτ).

        Args:
            state: ``(*B, 3)``. control: ``(*B, 2)``. dt: τ.

        Returns:
            ``(*B, 3, 2)``.
        """
        v, omega = self.body_velocity(control, dt)
        _, d_v, d_w = planar_step_jacobian(state, v, omega, dt, self.integration)
        k = self.meters_per_tick
        dv_dn = k / (2.0 * dt)
        dw_dn = k / (self.axle_length * dt)
        return torch.stack((dv_dn * d_v - dw_dn * d_w, dv_dn * d_v + dw_dn * d_w), -1)

    def calibration(self) -> list[Calibration]:
        return [
            Calibration(
                "wheel_diameter",
                self.wheel_diameter,
                "m",
                self.learn_wheel_diameter,
                arg="wheel_diameter",
            ),
            Calibration(
                "axle_length", self.axle_length, "m", self.learn_axle_length, arg="axle_length"
            ),
        ]
