"""Ackermann (car-like) steering, state (x, y, θ), control (v, φ).

The bicycle reduction gives the yaw rate ω = v tan φ / L with wheelbase L; the pose then
follows the unicycle step of :mod:`torchekf.models.diffdrive` (Euler or exact).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchekf.frames import PLANAR_POSE
from torchekf.models.base import MotionModel
from torchekf.models.diffdrive import planar_step, planar_step_jacobian
from torchekf.parameters import Calibration, Positive, positive_float, register_value

__all__ = ["Ackermann"]


class Ackermann(MotionModel):
    """Car-like motion: (x, y, θ) driven by speed v and steering angle φ.

    ω = v tan φ / L, then the planar step with (v, ω).

    Args:
        wheelbase: L > 0 in meters.
        integration: ``"exact"`` (default) or ``"euler"``.
        learn_wheelbase: make L learnable (stored as log L).
    """

    def __init__(
        self, wheelbase: float, integration: str = "exact", learn_wheelbase: bool = False
    ) -> None:
        super().__init__()
        wheelbase = positive_float(wheelbase, "wheelbase", "meters")
        if integration not in ("exact", "euler"):
            raise ValueError(f"integration must be 'exact' or 'euler', got {integration!r}")
        self.integration = integration
        self.learn_wheelbase = bool(learn_wheelbase)
        self.state_space = PLANAR_POSE
        self.control_dim = 2
        self.tangent_names = ("x", "y", "theta")
        self.position_indices = (0, 1)
        log_l = Positive().raw(torch.tensor(wheelbase))
        register_value(self, "log_wheelbase", log_l, self.learn_wheelbase)

    @property
    def wheelbase(self) -> Tensor:
        """L (0-d tensor)."""
        return Positive()(self.log_wheelbase)

    def calibration(self) -> list[Calibration]:
        return [
            Calibration("wheelbase", self.wheelbase, "m", self.learn_wheelbase, arg="wheelbase")
        ]

    def yaw_rate(self, control: Tensor) -> Tensor:
        """ω = v tan φ / L. Args: control ``(*B, 2)``. Returns ``(*B,)``."""
        return control[..., 0] * torch.tan(control[..., 1]) / self.wheelbase

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        return planar_step(state, control[..., 0], self.yaw_rate(control), dt, self.integration)

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        v, omega = control[..., 0], self.yaw_rate(control)
        jac, _, _ = planar_step_jacobian(state, v, omega, dt, self.integration)
        return planar_step(state, v, omega, dt, self.integration), jac
