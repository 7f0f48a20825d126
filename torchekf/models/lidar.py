"""Lidar projections: range-azimuth-elevation and the planar range / azimuth family.

A point p_s = (X, Y, Z) in the sensor frame (x forward, y left, z up) has

    r = ‖p_s‖,  ρ = ‖(X, Y)‖,  α = atan2(Y, X) ∈ (−π, π],  ε = atan2(Z, ρ) ∈ [−π/2, π/2]

(the spherical projection of :func:`~torchekf.models.distortion.spherical_projection`;
ε = asin(Z/r) is the inverse of p_s = r (cos ε cos α, cos ε sin α, sin ε), which
arctan(Z/r) is not). α is an angle: residuals wrap. The Jacobians are

    ∂r/∂p_s = p_sᵀ / r,   ∂α/∂p_s = (−Y, X, 0) / ρ²,   ∂ρ/∂p_s = (X, Y, 0) / ρ,
    ∂ε/∂p_s = (−Z X, −Z Y, ρ²) / (ρ r²).

* :class:`RangeAzimuthElevationLidar` — a 3-D lidar, z = (r, α, ε);
* :class:`RangeAzimuthLidar` — a 2-D scanner (e.g. a Hokuyo), z = (ρ, α), the range in
  its scan plane (the distance to a vertical pole; r for a point in the plane).

The planar family (:class:`PlanarRangeBearing`) also serves the range, bearing and
range-bearing sensors of :mod:`torchekf.models.range_bearing`. A point within 1e-6 m of
the sensor's z axis (ρ ≈ 0: no azimuth) is not valid; its prediction is the finite
placeholder 0 with a zero Jacobian. The inverses (mapping functions) are
p_s = r (cos ε cos α, cos ε sin α, sin ε) and p_s = (ρ cos α, ρ sin α, 0).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from torchekf.frames import PLANAR_POSE, Mount, stack_matrix
from torchekf.manifolds import Manifold, VectorSpace, wrap_angle
from torchekf.models.distortion import spherical_direction, spherical_projection
from torchekf.models.landmark import LandmarkSensor
from torchekf.parameters import Calibration

__all__ = [
    "LidarSensor",
    "PlanarRangeBearing",
    "RangeAzimuthElevationLidar",
    "RangeAzimuthLidar",
    "project_range_azimuth_elevation",
]

_MIN_RANGE = 1e-6


def _off_axis(points: Tensor) -> tuple[Tensor, Tensor]:
    """``(valid (*S), safe points (*S, 3))``: points on the z axis replaced by (1, 0, 0)."""
    x, y, z = points.unbind(-1)
    valid = x * x + y * y > _MIN_RANGE**2
    safe = torch.stack(
        (
            torch.where(valid, x, torch.ones_like(x)),
            torch.where(valid, y, torch.zeros_like(y)),
            torch.where(valid, z, torch.zeros_like(z)),
        ),
        -1,
    )
    return valid, safe


def project_range_azimuth_elevation(points: Tensor) -> tuple[Tensor, Tensor]:
    """(r, α, ε) and their Jacobian (module docstring); 0 on the z axis.

    Args:
        points: p_s ``(*S, 3)``.

    Returns:
        ``(z (*S, 3), J (*S, 3, 3))``.
    """
    valid, p = _off_axis(points)
    x, y, z = p.unbind(-1)
    rho2 = x * x + y * y
    rho = torch.sqrt(rho2)
    r2 = rho2 + z * z
    r = torch.sqrt(r2)
    angles = spherical_projection(p, frame="regular")
    values = torch.stack((r, wrap_angle(angles[..., 0]), angles[..., 1]), -1)
    zero = torch.zeros_like(x)
    jac = torch.stack(
        (
            p / r[..., None],
            torch.stack((-y, x, zero), -1) / rho2[..., None],
            torch.stack((-z * x, -z * y, rho2), -1) / (rho * r2)[..., None],
        ),
        -2,
    )
    return (
        torch.where(valid[..., None], values, 0.0),
        torch.where(valid[..., None, None], jac, 0.0),
    )


def project_range_azimuth(points: Tensor, components: tuple[str, ...]) -> tuple[Tensor, Tensor]:
    """The planar (ρ, α) (or either alone) and their Jacobian; 0 on the z axis.

    Args:
        points: p_s ``(*S, 3)``.
        components: names in order, each ``"range"`` (ρ) or an angle name (α).

    Returns:
        ``(z (*S, m), J (*S, m, 3))``.
    """
    valid, p = _off_axis(points)
    x, y, _ = p.unbind(-1)
    rho2 = x * x + y * y
    rho = torch.sqrt(rho2)
    zero = torch.zeros_like(x)
    values, rows = [], []
    for name in components:
        if name == "range":
            values.append(rho)
            rows.append(torch.stack((x, y, zero), -1) / rho[..., None])
        else:
            values.append(wrap_angle(torch.atan2(y, x)))
            rows.append(torch.stack((-y, x, zero), -1) / rho2[..., None])
    z = torch.where(valid[..., None], torch.stack(values, -1), 0.0)
    return z, torch.where(valid[..., None, None], torch.stack(rows, -2), 0.0)


class PlanarRangeBearing(LandmarkSensor, register=False):
    """Range ρ and/or azimuth α in the sensor's x-y plane (module docstring).

    The components are the ``measurement_names``: ``"range"`` (ρ), any other name an
    angle (α); with both it has a mapping function.
    """

    default_state_space = PLANAR_POSE

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        return project_range_azimuth(points, self.measurement_names)

    def point_valid(self, points: Tensor) -> Tensor:
        return _off_axis(points)[0]

    def point_range(self, points: Tensor) -> Tensor:
        """ρ = ‖(X, Y)‖, the range in the scan plane."""
        return torch.linalg.vector_norm(points[..., :2], dim=-1)

    @property
    def has_inverse(self) -> bool:
        return len(self.measurement_names) == 2

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        """p_s = (ρ cos α, ρ sin α, 0) from (ρ, α)."""
        if not self.has_inverse:
            raise NotImplementedError(
                f"{type(self).__name__} measures {self.measurement_names} only: no inverse"
            )
        rho, azimuth = measurement.unbind(-1)
        c, s = torch.cos(azimuth), torch.sin(azimuth)
        zero = torch.zeros_like(rho)
        jac = stack_matrix([[c, -rho * s], [s, rho * c], [zero, zero]])
        return torch.stack((rho * c, rho * s, zero), -1), jac


class LidarSensor(LandmarkSensor, register=False):
    """A lidar measuring K landmarks through a mount (shared constructor).

    Args:
        landmarks: the map ``(K, 3)`` (a 2-D scanner also takes ``(K, 2)``: z = 0); None
            without a map (give ``num_landmarks``).
        extrinsic: M ``(4, 4)`` with p_lidar = M · p_body; None = identity.
        max_range: largest range the lidar returns; None = unlimited.
        min_range: smallest range the lidar returns, ≥ 0.
        learn_extrinsic: learn the lidar's position and a rotation correction.
        state_space: the body state: planar (x, y, θ) by default, or a 3-D pose.
        num_landmarks: K without a map.
    """

    default_state_space = PLANAR_POSE
    _widths: tuple[int, ...] = (3,)

    def __init__(
        self,
        landmarks,
        extrinsic=None,
        max_range: float | None = None,
        min_range: float = 0.0,
        learn_extrinsic: bool = False,
        state_space: Manifold | Mapping | None = None,
        num_landmarks: int | None = None,
    ) -> None:
        super().__init__()
        mount = Mount(extrinsic, learn_translation=learn_extrinsic, learn_rotation=learn_extrinsic)
        self._setup(
            landmarks,
            mount,
            state_space,
            widths=self._widths,
            num_landmarks=num_landmarks,
            min_range=min_range,
            max_range=max_range,
        )

    def calibration(self) -> list[Calibration]:
        return self.mount_calibration()


class RangeAzimuthLidar(PlanarRangeBearing, LidarSensor):
    """2-D scanning lidar: z = (ρ, α), range in the scan plane and azimuth (m = 2).

    Landmarks ``(K, 3)`` or ``(K, 2)`` (z = 0); the range limits apply to ρ. Arguments:
    see :class:`LidarSensor`.
    """

    _widths = (2, 3)
    measurement_space = VectorSpace(2, angle_indices=(1,))
    measurement_names = ("range", "azimuth")


class RangeAzimuthElevationLidar(LidarSensor):
    """3-D lidar: z = (r, α, ε) of each of K landmarks (m = 3, α wrapped); the range
    limits apply to r. Arguments: see :class:`LidarSensor`."""

    measurement_space = VectorSpace(3, angle_indices=(1,))
    measurement_names = ("range", "azimuth", "elevation")

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        return project_range_azimuth_elevation(points)

    def point_valid(self, points: Tensor) -> Tensor:
        return _off_axis(points)[0]

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        """p_s = r (cos ε cos α, cos ε sin α, sin ε) from (r, α, ε)."""
        r, azimuth, elevation = measurement.unbind(-1)
        unit = spherical_direction(measurement[..., 1:], frame="regular")
        ce, se = torch.cos(elevation), torch.sin(elevation)
        ca, sa = torch.cos(azimuth), torch.sin(azimuth)
        d_azimuth = torch.stack((-ce * sa, ce * ca, torch.zeros_like(ce)), -1) * r[..., None]
        d_elevation = torch.stack((-se * ca, -se * sa, ce), -1) * r[..., None]
        jac = torch.stack((unit, d_azimuth, d_elevation), -1)
        return unit * r[..., None], jac
