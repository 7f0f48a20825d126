"""Range and bearing to K known landmarks from a planar robot (lecture "Common Observation
Models": range sensor, bearing sensor).

State (x, y, θ); landmark m_k = (m_x, m_y) (a third coordinate, if given, is ignored:
these are planar sensors). The sensor sits at the offset o = (o_x, o_y) in the robot
frame and shares the robot's heading:

    p_s = p + R(θ) o,                 Δ = m − p_s = (a, b),     r = ‖Δ‖
    range:    z = r
    bearing:  z = wrap(atan2(b, a) − θ)                    (wrapped to (−π, π])

The lecture writes the bearing as arctan((m₂ − p₂)/(m₁ − p₁)) − θ; that loses the
quadrant and is not wrapped — atan2 and a wrapped residual are used here.

Jacobians with respect to the tangent δ = (δx, δy, δθ), with w = R(θ) o the offset in
the world frame (∂Δ/∂(x, y) = −I, ∂Δ/∂θ = (w_y, −w_x)):

    ∂r/∂(x, y, θ) = (−a, −b, a w_y − b w_x) / r
    ∂β/∂(x, y, θ) = (b, −a, −(a w_x + b w_y)) / r² − (0, 0, 1)

A landmark closer than 1e-6 m to the sensor has no bearing: it is not ``valid``, and
the prediction there is the finite placeholder 0 with a zero Jacobian (no NaN in values
or gradients).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.models.base import ObservationModel, check_landmarks
from torchekf.models.diffdrive import PLANAR_POSE
from torchekf.parameters import register_value

__all__ = ["RangeSensor", "BearingSensor", "RangeBearingSensor"]

_MIN_RANGE = 1e-6


class _PlanarLandmarkSensor(ObservationModel):
    """Shared geometry of the range / bearing sensors; ``_components`` picks the outputs.

    Args:
        landmarks: world points m_k, ``(K, 2)`` or ``(K, 3)`` (only x, y are used).
        sensor_offset: (o_x, o_y), the sensor position in the robot frame (meters).
        max_range: the sensor returns a landmark only up to this range (``visible``);
            None = unlimited.
        min_range: and only from this range on (``visible``), ≥ 0.
        learn_sensor_offset: make the offset a learnable parameter.
    """

    _components: tuple[str, ...] = ("range", "bearing")

    def __init__(
        self,
        landmarks,
        sensor_offset: Sequence[float] = (0.0, 0.0),
        max_range: float | None = None,
        min_range: float = 0.0,
        learn_sensor_offset: bool = False,
    ) -> None:
        super().__init__()
        lm = check_landmarks(landmarks, (2, 3))
        offset = torch.as_tensor(sensor_offset, dtype=lm.dtype)
        if offset.shape != (2,) or not torch.isfinite(offset).all():
            raise ValueError(
                f"sensor_offset must be two finite numbers (dx, dy), got {sensor_offset!r}"
            )
        if not (math.isfinite(float(min_range)) and float(min_range) >= 0):
            raise ValueError(f"min_range must be a finite number >= 0 (meters), got {min_range!r}")
        if max_range is not None and not float(max_range) > float(min_range):
            raise ValueError(
                f"max_range must be > min_range ({min_range!r}) or None, got {max_range!r}"
            )
        self.register_buffer("landmarks", lm)
        self.learn_sensor_offset = bool(learn_sensor_offset)
        register_value(self, "sensor_offset", offset, self.learn_sensor_offset)
        self.max_range = None if max_range is None else float(max_range)
        self.min_range = float(min_range)
        self.state_space = PLANAR_POSE
        self.measurement_names = self._components
        angles = tuple(i for i, name in enumerate(self._components) if name == "bearing")
        self.measurement_space = VectorSpace(len(self._components), angle_indices=angles)
        self.num_landmarks = lm.shape[0]

    def _landmarks(self, index: Tensor | None) -> Tensor:
        lm = self.landmarks[:, :2]
        return lm if index is None else lm[index]

    def _offsets(self, state: Tensor, index: Tensor | None) -> tuple[Tensor, ...]:
        """Δ = m − p_s = (a, b) and w = R(θ) o = (w_x, w_y), each ``(*B, K)``."""
        lm = self._landmarks(index)
        c, s = torch.cos(state[..., 2:3]), torch.sin(state[..., 2:3])
        ox, oy = self.sensor_offset.unbind(-1)
        wx, wy = c * ox - s * oy, s * ox + c * oy
        a = lm[..., 0] - state[..., 0:1] - wx
        b = lm[..., 1] - state[..., 1:2] - wy
        return a, b, wx.expand_as(a), wy.expand_as(a)

    def _geometry(self, state: Tensor, index: Tensor | None) -> tuple[Tensor, ...]:
        """(a, b, w_x, w_y, valid), each ``(*B, K)`` (K' with ``index``); a, b are made
        safe, (1, 0), where the landmark is within 1e-6 m of the sensor."""
        a, b, wx, wy = self._offsets(state, index)
        valid = a * a + b * b > _MIN_RANGE**2
        a = torch.where(valid, a, torch.ones_like(a))
        b = torch.where(valid, b, torch.zeros_like(b))
        return a, b, wx, wy, valid

    def _predict(
        self, state: Tensor, index: Tensor | None, with_jacobian: bool
    ) -> tuple[Tensor, Tensor | None]:
        a, b, wx, wy, valid = self._geometry(state, index)
        r2 = a * a + b * b
        r = torch.sqrt(r2)
        values, rows = [], []
        for name in self._components:
            if name == "range":
                values.append(r)
                if with_jacobian:
                    rows.append(torch.stack((-a, -b, a * wy - b * wx), -1) / r[..., None])
            else:
                values.append(wrap_angle(torch.atan2(b, a) - state[..., 2:3]))
                if with_jacobian:
                    rows.append(torch.stack((b / r2, -a / r2, -(a * wx + b * wy) / r2 - 1.0), -1))
        z = torch.where(valid[..., None], torch.stack(values, -1), 0.0)
        if not with_jacobian:
            return z, None
        jac = torch.where(valid[..., None, None], torch.stack(rows, -2), 0.0)
        return z, jac

    def ranges(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Sensor-to-landmark distances ‖m − p_s‖ (not masked), ``(*B, K)``.

        Args:
            state: ``(*B, 3)``.
            index: optional landmark indices ``(B, K')``.
        """
        a, b, _, _ = self._offsets(state, index)
        return torch.hypot(a, b)

    def forward(self, state: Tensor) -> Tensor:
        """Predicted measurements. Args: state ``(*B, 3)``. Returns ``(*B, K, m)``."""
        return self._predict(state, None, with_jacobian=False)[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Measurements and analytic H (module docstring), ``(*B, K, m)``, ``(*B, K, m, 3)``."""
        return self._predict(state, index, with_jacobian=True)

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Landmarks farther than 1e-6 m from the sensor, bool ``(*B, K)`` (or ``(B, K')``)."""
        return self._geometry(state, index)[-1]

    def visible(self, state: Tensor) -> Tensor:
        """Valid and within [min_range, max_range], bool ``(*B, K)``."""
        r = self.ranges(state)
        out = self.valid(state) & (r >= self.min_range)
        if self.max_range is not None:
            out = out & (r <= self.max_range)
        return out

    def spec(self) -> dict:
        return {
            "class": type(self).__name__,
            "landmarks": self.landmarks.tolist(),
            "sensor_offset": self.sensor_offset.detach().tolist(),
            "max_range": self.max_range,
            "min_range": self.min_range,
            "learn_sensor_offset": self.learn_sensor_offset,
        }


class RangeSensor(_PlanarLandmarkSensor):
    """Distance z = ‖m_k − p_s‖ to each of K known landmarks (m = 1 per block).

    Args:
        landmarks: world points m_k, ``(K, 2)`` or ``(K, 3)`` (only x, y are used).
        sensor_offset: (o_x, o_y), the sensor position in the robot frame (meters).
        max_range: largest range the sensor returns (``visible``); None = unlimited.
        min_range: smallest range the sensor returns (``visible``), ≥ 0.
        learn_sensor_offset: make the offset a learnable parameter.
    """

    _components = ("range",)


class BearingSensor(_PlanarLandmarkSensor):
    """Bearing z = wrap(atan2(m_y − p_y, m_x − p_x) − θ) of each of K known landmarks.

    Measurement space ``VectorSpace(1, angle_indices=(0,))``: residuals wrap.

    Args:
        landmarks: world points m_k, ``(K, 2)`` or ``(K, 3)`` (only x, y are used).
        sensor_offset: (o_x, o_y), the sensor position in the robot frame (meters).
        max_range: largest range at which a landmark is seen (``visible``); None = any.
        min_range: smallest range at which a landmark is seen (``visible``), ≥ 0.
        learn_sensor_offset: make the offset a learnable parameter.
    """

    _components = ("bearing",)


class RangeBearingSensor(_PlanarLandmarkSensor):
    """z = (range, bearing) of each of K known landmarks (m = 2, bearing wrapped).

    Measurement space ``VectorSpace(2, angle_indices=(1,))``.

    Args:
        landmarks: world points m_k, ``(K, 2)`` or ``(K, 3)`` (only x, y are used).
        sensor_offset: (o_x, o_y), the sensor position in the robot frame (meters).
        max_range: largest range the sensor returns (``visible``); None = unlimited.
        min_range: smallest range the sensor returns (``visible``), ≥ 0.
        learn_sensor_offset: make the offset a learnable parameter.
    """

    _components = ("range", "bearing")
