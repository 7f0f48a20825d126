"""Range and bearing to K landmarks from a sensor on a planar robot.

The sensor sits at the offset o = (o_x, o_y) in the robot frame and shares the robot's
heading (a mount with translation (o_x, o_y, 0) and no rotation), so with
p_s = R(θ)ᵀ(m − p) − o the landmark in the sensor frame (:mod:`torchekf.models.landmark`)

    range:    z = ‖(p_s,x, p_s,y)‖ = ‖m − p − R(θ) o‖
    bearing:  z = atan2(p_s,y, p_s,x) = wrap(atan2(m_y − p_y', m_x − p_x') − θ),

p' = p + R(θ) o the sensor's position, wrapped to (−π, π] (an angle: residuals wrap).
Only x, y of a landmark matter. These are the planar projections of
:class:`~torchekf.models.lidar.PlanarRangeBearing`; a landmark closer than 1e-6 m has no
bearing: it is not valid, and its prediction is the finite placeholder 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from torchekf.frames import Mount
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.lidar import PlanarRangeBearing
from torchekf.parameters import Calibration, finite_vector

__all__ = ["RangeSensor", "BearingSensor", "RangeBearingSensor"]


class _OffsetSensor(PlanarRangeBearing):
    """Shared constructor of the range / bearing sensors.

    Args:
        landmarks: the map ``(K, 2)`` or ``(K, 3)`` (only x, y matter); None without a
            map (2-D landmarks; give ``num_landmarks``).
        sensor_offset: (o_x, o_y), the sensor position in the robot frame (meters).
        max_range: the sensor returns a landmark only up to this range; None = unlimited.
        min_range: and only from this range on, ≥ 0.
        learn_sensor_offset: make the offset a learnable parameter.
        state_space: the robot state, planar (x, y, θ) by default.
        num_landmarks: K without a map.
    """

    def __init__(
        self,
        landmarks,
        sensor_offset: Sequence[float] = (0.0, 0.0),
        max_range: float | None = None,
        min_range: float = 0.0,
        learn_sensor_offset: bool = False,
        state_space: Manifold | Mapping | None = None,
        num_landmarks: int | None = None,
    ) -> None:
        super().__init__()
        offset = finite_vector(sensor_offset, "sensor_offset", 2, " (dx, dy)")
        mount = Mount(
            translation=torch.cat((offset, offset.new_zeros(1))),
            learn_translation=learn_sensor_offset,
        )
        self._setup(
            landmarks,
            mount,
            state_space,
            widths=(2, 3),
            num_landmarks=num_landmarks,
            min_range=min_range,
            max_range=max_range,
        )

    @property
    def sensor_offset(self) -> torch.Tensor:
        """(o_x, o_y) ``(2,)`` (in the graph)."""
        return self.mount.translation[:2]

    def calibration(self) -> list[Calibration]:
        return [
            Calibration(
                "sensor_offset",
                self.sensor_offset,
                "m",
                self.mount.learn_translation,
                ("x", "y"),
                relative_error=False,
                arg="sensor_offset",
            )
        ]


class RangeSensor(_OffsetSensor):
    """Distance z = ‖m_k − p'‖ to each of K landmarks (m = 1 per block); see
    :class:`_OffsetSensor` for the arguments."""

    measurement_space = VectorSpace(1)
    measurement_names = ("range",)


class BearingSensor(_OffsetSensor):
    """Bearing z = wrap(atan2(m_y − p'_y, m_x − p'_x) − θ) of each of K landmarks (m = 1,
    wrapped); see :class:`_OffsetSensor` for the arguments."""

    measurement_space = VectorSpace(1, angle_indices=(0,))
    measurement_names = ("bearing",)


class RangeBearingSensor(_OffsetSensor):
    """z = (range, bearing) of each of K landmarks (m = 2, bearing wrapped); it has a
    mapping function. See :class:`_OffsetSensor` for the arguments."""

    measurement_space = VectorSpace(2, angle_indices=(1,))
    measurement_names = ("range", "bearing")
