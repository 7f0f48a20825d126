"""Lidar range-azimuth(-elevation) of K known landmarks from a planar robot (lecture
"Laser Range-Azimuth-Elevation Model").

Chain of frames: world → robot → lidar, with the fixed 4×4 robot→lidar extrinsic M
(p_lidar = M · p_robot, as for the camera):

    p_r = R(θ)ᵀ (m − t),   t = (x, y, 0)            (world → robot)
    m̄   = M [p_r; 1] = (X, Y, Z)                    (robot → lidar)
    r = ‖m̄‖,  α = wrap(atan2(Y, X)),  ε = atan2(Z, ρ),  ρ = ‖(X, Y)‖

The lecture's elevation arctan(m̄_z/‖m̄‖) is not the inverse of its own spherical model
m̄ = r (cos ε cos α, cos ε sin α, sin ε); ε = atan2(Z, ρ) = asin(Z/r) is. Its azimuth
arctan(m̄_y/m̄_x) loses the quadrant; atan2 is used. α is an angle (residuals wrap);
ε ∈ [−π/2, π/2] needs no wrapping.

Jacobians (chain rule, with P_X, P_Y, P_Z the rows of ∂m̄/∂(x, y, θ) = R_M ∂p_r/∂x):

    ∂r = (X P_X + Y P_Y + Z P_Z) / r
    ∂α = (X P_Y − Y P_X) / ρ²
    ∂ε = (ρ² P_Z − Z (X P_X + Y P_Y)) / (ρ r²)

:class:`RangeAzimuthLidar` is the 2-D scanner (e.g. a Hokuyo): z = (ρ, α), the range in
its scan plane (the distance to a vertical pole; equal to r for a point in the plane).

A landmark within 1e-6 m of the lidar's z axis (ρ ≈ 0: no azimuth) is not ``valid``; the
prediction there is the finite placeholder 0 with a zero Jacobian (no NaN in values or
gradients). The inverse model lifts a measurement back to a world point:
m̄ = r (cos ε cos α, cos ε sin α, sin ε), p_r = M⁻¹ m̄, m = R(θ) p_r + t.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchekf.extrinsics import check_transform
from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.models.base import ObservationModel, check_landmarks
from torchekf.models.camera import planar_sensor_points, planar_sensor_to_world
from torchekf.models.diffdrive import PLANAR_POSE

__all__ = ["RangeAzimuthElevationLidar", "RangeAzimuthLidar"]

_MIN_RANGE = 1e-6


class _Lidar(ObservationModel):
    """Shared geometry of the lidars; ``_planar`` selects (ρ, α) over (r, α, ε)."""

    _planar: bool = False

    def __init__(
        self,
        landmarks,
        extrinsic=None,
        max_range: float | None = None,
        min_range: float = 0.0,
    ) -> None:
        super().__init__()
        lm = check_landmarks(landmarks, (2, 3) if self._planar else (3,))
        if not (math.isfinite(float(min_range)) and float(min_range) >= 0):
            raise ValueError(f"min_range must be a finite number >= 0 (meters), got {min_range!r}")
        if max_range is not None and not float(max_range) > float(min_range):
            raise ValueError(
                f"max_range must be > min_range ({min_range!r}) or None, got {max_range!r}"
            )
        if extrinsic is None:
            extrinsic = torch.eye(4, dtype=lm.dtype)
        self.register_buffer("landmarks", lm)
        self.register_buffer("extrinsic", check_transform(extrinsic, "extrinsic").to(lm.dtype))
        self.max_range = None if max_range is None else float(max_range)
        self.min_range = float(min_range)
        self.state_space = PLANAR_POSE
        if self._planar:
            self.measurement_names = ("range", "azimuth")
            self.measurement_space = VectorSpace(2, angle_indices=(1,))
        else:
            self.measurement_names = ("range", "azimuth", "elevation")
            self.measurement_space = VectorSpace(3, angle_indices=(1,))
        self.num_landmarks = lm.shape[0]

    def _landmarks(self, index: Tensor | None) -> Tensor:
        lm = self.landmarks
        if lm.shape[1] == 2:
            lm = torch.cat((lm, torch.zeros_like(lm[:, :1])), -1)
        return lm if index is None else lm[index]

    def lidar_points(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Landmarks in the lidar frame, m̄, and ∂m̄/∂(x, y, θ).

        Args:
            state: ``(*B, 3)``.
            index: optional landmark indices ``(B, K')``.

        Returns:
            ``(m̄ (*B, K, 3), ∂m̄/∂x (*B, K, 3, 3))`` (K' landmarks with ``index``).
        """
        return planar_sensor_points(state, self._landmarks(index), self.extrinsic)

    def _predict(
        self, state: Tensor, index: Tensor | None, with_jacobian: bool
    ) -> tuple[Tensor, Tensor | None]:
        points, jac_p = self.lidar_points(state, index)
        x, y, z = points.unbind(-1)
        valid = x * x + y * y > _MIN_RANGE**2
        # Safe values, (1, 0, 0), off the z axis: finite everywhere, masked below.
        x = torch.where(valid, x, torch.ones_like(x))
        y = torch.where(valid, y, torch.zeros_like(y))
        z = torch.where(valid, z, torch.zeros_like(z))
        rho2 = x * x + y * y
        rho = torch.sqrt(rho2)
        azimuth = wrap_angle(torch.atan2(y, x))
        if self._planar:
            values = torch.stack((rho, azimuth), -1)
        else:
            r2 = rho2 + z * z
            values = torch.stack((torch.sqrt(r2), azimuth, torch.atan2(z, rho)), -1)
        values = torch.where(valid[..., None], values, 0.0)
        if not with_jacobian:
            return values, None
        px, py, pz = jac_p.unbind(-2)
        x, y, z = x[..., None], y[..., None], z[..., None]
        rho, rho2 = rho[..., None], rho2[..., None]
        planar_dot = x * px + y * py
        h_azimuth = (x * py - y * px) / rho2
        if self._planar:
            rows = (planar_dot / rho, h_azimuth)
        else:
            r2 = rho2 + z * z
            h_range = (planar_dot + z * pz) / torch.sqrt(r2)
            h_elevation = (rho2 * pz - z * planar_dot) / (rho * r2)
            rows = (h_range, h_azimuth, h_elevation)
        jac = torch.where(valid[..., None, None], torch.stack(rows, -2), 0.0)
        return values, jac

    def forward(self, state: Tensor) -> Tensor:
        """Predicted measurements. Args: state ``(*B, 3)``. Returns ``(*B, K, m)``."""
        return self._predict(state, None, with_jacobian=False)[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Measurements and analytic H (module docstring), ``(*B, K, m)``, ``(*B, K, m, 3)``."""
        return self._predict(state, index, with_jacobian=True)

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Landmarks off the lidar's z axis (ρ > 1e-6 m), bool ``(*B, K)`` (or ``(B, K')``)."""
        points, _ = self.lidar_points(state, index)
        return points[..., 0] ** 2 + points[..., 1] ** 2 > _MIN_RANGE**2

    def visible(self, state: Tensor) -> Tensor:
        """Valid and the measured range within [min_range, max_range], bool ``(*B, K)``."""
        points, _ = self.lidar_points(state)
        dims = 2 if self._planar else 3
        r = torch.linalg.vector_norm(points[..., :dims], dim=-1)
        out = (points[..., 0] ** 2 + points[..., 1] ** 2 > _MIN_RANGE**2) & (r >= self.min_range)
        if self.max_range is not None:
            out = out & (r <= self.max_range)
        return out

    def inverse(self, state: Tensor, measurement: Tensor) -> Tensor:
        """The inverse observation model: world points from measurements at ``state``.

        m̄ = r (cos ε cos α, cos ε sin α, sin ε) (ε = 0 for the planar lidar: the point in
        the scan plane), p_r = M⁻¹ m̄, m = R(θ) p_r + t.

        Args:
            state: ``(*B, 3)``.
            measurement: ``(*B, K, m)``.

        Returns:
            World points ``(*B, K, 3)``.
        """
        r, azimuth = measurement[..., 0], measurement[..., 1]
        if self._planar:
            elevation = torch.zeros_like(r)
        else:
            elevation = measurement[..., 2]
        flat = r * torch.cos(elevation)
        points = torch.stack(
            (flat * torch.cos(azimuth), flat * torch.sin(azimuth), r * torch.sin(elevation)), -1
        )
        return planar_sensor_to_world(state, points, self.extrinsic)

    def spec(self) -> dict:
        return {
            "class": type(self).__name__,
            "landmarks": self.landmarks.tolist(),
            "extrinsic": self.extrinsic.tolist(),
            "max_range": self.max_range,
            "min_range": self.min_range,
        }


class RangeAzimuthElevationLidar(_Lidar):
    """3-D lidar: z = (r, α, ε) of each of K known world landmarks (m = 3, α wrapped).

    Measurement space ``VectorSpace(3, angle_indices=(1,))``.

    Args:
        landmarks: world points m_k, ``(K, 3)``.
        extrinsic: M ``(4, 4)`` with p_lidar = M · p_robot; None = identity.
        max_range: largest range r the lidar returns (``visible``); None = unlimited.
        min_range: smallest range r the lidar returns (``visible``), ≥ 0.
    """

    _planar = False


class RangeAzimuthLidar(_Lidar):
    """2-D scanning lidar: z = (ρ, α), range in the scan plane and azimuth (m = 2).

    ρ = ‖(X, Y)‖ of the landmark in the lidar frame, α = atan2(Y, X) (wrapped).
    Measurement space ``VectorSpace(2, angle_indices=(1,))``.

    Args:
        landmarks: world points m_k, ``(K, 3)``, or ``(K, 2)`` (then z = 0).
        extrinsic: M ``(4, 4)`` with p_lidar = M · p_robot; None = identity.
        max_range: largest range ρ the lidar returns (``visible``); None = unlimited.
        min_range: smallest range ρ the lidar returns (``visible``), ≥ 0.
    """

    _planar = True
