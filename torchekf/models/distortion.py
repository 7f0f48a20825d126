"""Radial lens distortion, a distorted pinhole camera, and the spherical projection.

Direction of the radial model
-----------------------------
An observation model maps a point to the pixel the lens puts it on, so it needs
UNDISTORTED → DISTORTED. :func:`distort` implements exactly that on normalised image
coordinates x_n = (X/Z, Y/Z) (camera optical frame, centred on the principal point, in
units of the focal length):

    x_d = x_n (1 + a₁ r² + a₂ r⁴),    r = ‖x_n‖              (Brown–Conrady, OpenCV k₁, k₂)

and the pixel is u = f_x x_d + s y_d + c_x, v = f_y y_d + c_y. The textbook form
x = x_d (1 + a₁ r² + a₂ r⁴) with r = ‖x_d‖ is the INVERSE direction (distorted →
undistorted, what one uses to rectify an image); its coefficients are not those of
:func:`distort` (the two polynomials are only approximate inverses of each other).
:func:`undistort` inverts :func:`distort` exactly (Newton's method). The model is applied
to coordinates centred on the principal point and scaled by the focal length
(normalised coordinates), not to raw pixels with the origin in the image corner.

The radial map r ↦ r (1 + a₁ r² + a₂ r⁴) is invertible only while it increases,
1 + 3 a₁ t + 5 a₂ t² > 0 for all t = r² up to the point's; beyond that (strong barrel
distortion far outside the field of view) points fold back into the image. Such points
are not ``valid`` for :class:`RadialPinholeCamera` and :func:`undistort` has no unique
answer there.

Spherical projection
--------------------
π_s(x) = x/‖x‖ maps a point onto the unit sphere, a 2-DoF direction;
:func:`spherical_projection` returns it as (azimuth α, elevation ε) in the convention of
the lidar models (the "regular" frame: x forward, y left, z up):

    π_s = (cos ε cos α, cos ε sin α, sin ε),   α = atan2(y, x) ∈ (−π, π],
    ε = atan2(z, ‖(x, y)‖) ∈ [−π/2, π/2].

For a camera optical-frame point (X right, Y down, Z forward) the regular-frame
coordinates are (Z, −X, −Y) (the optical-to-regular rotation), so α = atan2(−X, Z) is
positive to the LEFT (counter-clockwise seen from above; u decreases with α) and
ε = atan2(−Y, √(X² + Z²)) is positive UP (v decreases with ε); (0, 0) is the optical axis.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from torchekf.frames import stack_matrix
from torchekf.manifolds import VectorSpace
from torchekf.models.camera import CameraSensor, PinholeIntrinsics, safe_depth
from torchekf.parameters import Calibration, finite_vector, register_value

__all__ = [
    "distort",
    "distort_jacobian",
    "undistort",
    "distortion_is_monotone",
    "RadialPinholeCamera",
    "spherical_projection",
    "spherical_direction",
]

_FRAMES = ("optical", "regular")
_POLE = 1e-24  # ρ² below which the azimuth is undefined (ρ < 1e-12)


def _check_plane(x: Tensor, name: str) -> None:
    if not isinstance(x, Tensor) or x.shape[-1:] != (2,):
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(
            f"{name} must have shape (*B, 2) (normalised image coordinates), got {shape}"
        )


def _coefficients(a1, a2, like: Tensor) -> tuple[Tensor, Tensor]:
    a1 = torch.as_tensor(a1, dtype=like.dtype, device=like.device)
    a2 = torch.as_tensor(a2, dtype=like.dtype, device=like.device)
    return a1, a2


def distort(x_n: Tensor, a1, a2) -> Tensor:
    """UNDISTORTED → DISTORTED normalised coordinates: x_d = x_n (1 + a₁ r² + a₂ r⁴).

    r = ‖x_n‖ (the undistorted radius). This is the direction an observation model needs;
    x = x_d (1 + a₁ r² + a₂ r⁴) is the inverse direction (see the module docstring).

    Args:
        x_n: ``(*B, 2)``.
        a1, a2: radial coefficients (floats or tensors broadcasting with ``x_n[..., 0]``).

    Returns:
        x_d ``(*B, 2)``.
    """
    _check_plane(x_n, "x_n")
    a1, a2 = _coefficients(a1, a2, x_n)
    r2 = x_n.pow(2).sum(-1)
    return x_n * (1.0 + a1 * r2 + a2 * r2 * r2)[..., None]


def distort_jacobian(x_n: Tensor, a1, a2) -> tuple[Tensor, Tensor]:
    """x_d and ∂x_d/∂x_n = g I + 2 g'(r²) x_n x_nᵀ, g = 1 + a₁ r² + a₂ r⁴, g' = a₁ + 2 a₂ r².

    Args:
        x_n: ``(*B, 2)``. a1, a2: as for :func:`distort`.

    Returns:
        ``(x_d (*B, 2), J (*B, 2, 2))``.
    """
    _check_plane(x_n, "x_n")
    a1, a2 = _coefficients(a1, a2, x_n)
    r2 = x_n.pow(2).sum(-1)
    g = 1.0 + a1 * r2 + a2 * r2 * r2
    dg = 2.0 * (a1 + 2.0 * a2 * r2)
    eye = torch.eye(2, dtype=x_n.dtype, device=x_n.device)
    jac = g[..., None, None] * eye + dg[..., None, None] * x_n[..., :, None] * x_n[..., None, :]
    return x_n * g[..., None], jac


def distortion_is_monotone(r2: Tensor, a1, a2) -> Tensor:
    """Whether r ↦ r (1 + a₁ r² + a₂ r⁴) increases on [0, r]: 1 + 3 a₁ t + 5 a₂ t² > 0 on [0, r²].

    Args:
        r2: squared undistorted radii ``(*B)``. a1, a2: as for :func:`distort`.

    Returns:
        bool ``(*B)``.
    """
    a1, a2 = _coefficients(a1, a2, r2)
    h_end = 1.0 + 3.0 * a1 * r2 + 5.0 * a2 * r2 * r2
    safe_a2 = torch.where(a2 > 0, a2, torch.ones_like(a2))
    vertex = -3.0 * a1 / (10.0 * safe_a2)
    interior = (a2 > 0) & (vertex > 0) & (vertex < r2)
    h_vertex = 1.0 - 9.0 * a1 * a1 / (20.0 * safe_a2)
    return (h_end > 0) & (~interior | (h_vertex > 0))


def undistort(x_d: Tensor, a1, a2, iterations: int = 20) -> Tensor:
    """DISTORTED → UNDISTORTED normalised coordinates, the exact inverse of :func:`distort`.

    Solves t g(t)² = ‖x_d‖² for t = r² (g = 1 + a₁ t + a₂ t²) by Newton's method from
    t = ‖x_d‖² (a fixed number of steps, so it runs under ``vmap``), then x_n = x_d / g(t).
    The iterations run on detached values and one last Newton step is taken in the graph,
    which gives the implicit-function gradient w.r.t. x_d, a₁ and a₂. Converges
    (quadratically) where the radial map is monotone (:func:`distortion_is_monotone`).

    Args:
        x_d: ``(*B, 2)``. a1, a2: as for :func:`distort`.
        iterations: Newton steps (≥ 1).

    Returns:
        x_n ``(*B, 2)``.
    """
    _check_plane(x_d, "x_d")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations!r}")
    a1, a2 = _coefficients(a1, a2, x_d)
    rd2 = x_d.pow(2).sum(-1)

    def newton(t: Tensor, b1: Tensor, b2: Tensor, target: Tensor) -> Tensor:
        g = 1.0 + b1 * t + b2 * t * t
        h = 1.0 + 3.0 * b1 * t + 5.0 * b2 * t * t
        slope = g * h
        slope = torch.where(slope > 1e-12, slope, torch.ones_like(slope))
        return (t - (t * g * g - target) / slope).clamp(min=0.0)

    t = rd2.detach()
    b1, b2 = a1.detach(), a2.detach()
    for _ in range(int(iterations)):
        t = newton(t, b1, b2, rd2.detach())
    t = newton(t, a1, a2, rd2)
    return x_d / (1.0 + a1 * t + a2 * t * t)[..., None]


class RadialPinholeCamera(CameraSensor):
    """Pixels (u, v) of K landmarks through a radially distorted pinhole lens.

    With p_c = (X, Y, Z) the landmark in the camera's optical frame:

        x_n = (X/Z, Y/Z),   x_d = distort(x_n, a₁, a₂)   (UNDISTORTED → DISTORTED),
        u = f_x x_d + s y_d + c_x,   v = f_y y_d + c_y,

    and J = ∂(u, v)/∂p_c = [[f_x, s], [0, f_y]] · D · N with D = ∂x_d/∂x_n
    (:func:`distort_jacobian`) and N = ∂x_n/∂p_c = [[1/Z, 0, −x_n/Z], [0, 1/Z, −y_n/Z]].

    ``point_valid``: Z > min depth and the radial map monotone up to the point's radius;
    ``point_visible``: valid, Z < max depth and inside the image. A monocular camera has
    no mapping function of its own: :meth:`inverse` needs the depths.

    Args:
        landmarks: the map ``(K, 3)``; None without a map (give ``num_landmarks``).
        intrinsics: a :class:`PinholeIntrinsics` or a mapping ``{fx, fy, cx, cy[, skew]}``.
        distortion: (a₁, a₂), dimensionless (normalised coordinates).
        extrinsic: M ``(4, 4)``, body → camera (p_cam = M p_body); default identity.
        learn_distortion: learn (a₁, a₂).
        **camera: the other arguments of :class:`~torchekf.models.camera.CameraSensor`
            (image_size, depth_range, learn_intrinsics, learn_skew, learn_extrinsic,
            state_space — ``SE3Space()`` by default —, num_landmarks).
    """

    measurement_space = VectorSpace(2)
    measurement_names = ("u", "v")

    def __init__(
        self,
        landmarks,
        intrinsics: PinholeIntrinsics | Mapping,
        distortion: Sequence[float] = (0.0, 0.0),
        extrinsic=None,
        learn_distortion: bool = True,
        **camera: Any,
    ) -> None:
        super().__init__(landmarks, intrinsics, extrinsic, **camera)
        coeffs = finite_vector(distortion, "distortion", 2, " (a1, a2)")
        self.learn_distortion = bool(learn_distortion)
        register_value(self, "distortion", coeffs, self.learn_distortion)

    def _normalised(self, p_c: Tensor) -> tuple[Tensor, Tensor]:
        inv = 1.0 / safe_depth(p_c[..., 2], self.depth_range[0])
        return p_c[..., :2] * inv[..., None], inv

    def _pixels(self, x_d: Tensor) -> Tensor:
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        u = fx * x_d[..., 0] + s * x_d[..., 1] + cx
        v = fy * x_d[..., 1] + cy
        return torch.stack((u, v), -1)

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        x_n, inv = self._normalised(points)
        a1, a2 = self.distortion.unbind()
        x_d, dist = distort_jacobian(x_n, a1, a2)
        fx, fy, _, _, s = self.intrinsics.values().unbind(-1)
        zero = torch.zeros_like(inv)
        normal = stack_matrix([[inv, zero, -x_n[..., 0] * inv], [zero, inv, -x_n[..., 1] * inv]])
        d_n = dist @ normal
        jac = torch.stack((fx * d_n[..., 0, :] + s * d_n[..., 1, :], fy * d_n[..., 1, :]), -2)
        return self._pixels(x_d), jac

    def point_valid(self, points: Tensor) -> Tensor:
        x_n, _ = self._normalised(points)
        a1, a2 = self.distortion.unbind()
        monotone = distortion_is_monotone(x_n.pow(2).sum(-1), a1, a2)
        return super().point_valid(points) & monotone

    def point_visible(self, points: Tensor, measurement: Tensor) -> Tensor:
        return super().point_visible(points, measurement) & self.point_valid(points)

    def inverse(self, state: Tensor, measurement: Tensor, depth: Tensor) -> Tensor:
        """World points from pixels and their depths Z (a monocular camera has no depth).

        y_d = (v − c_y)/f_y, x_d = (u − c_x − s y_d)/f_x, x_n = undistort(x_d),
        p_c = Z (x_n, y_n, 1), then through the mount and the pose frame to the world.

        Args:
            state: ``(*B, n)``.
            measurement: (u, v) ``(*B, K, 2)``.
            depth: Z ``(*B, K)``.

        Returns:
            ``(*B, K, 3)``.
        """
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        y_d = (measurement[..., 1] - cy) / fy
        x_d = (measurement[..., 0] - cx - s * y_d) / fx
        a1, a2 = self.distortion.unbind()
        x_n = undistort(torch.stack((x_d, y_d), -1), a1, a2)
        p_c = torch.cat((x_n * depth[..., None], depth[..., None]), -1)
        q, _ = self.mount.to_body(p_c)
        return self.frame.to_world(state, q)[0]

    def calibration(self) -> list[Calibration]:
        return [
            *self.intrinsics.calibration(),
            Calibration(
                "distortion",
                self.distortion,
                "",
                self.learn_distortion,
                ("a1", "a2"),
                relative_error=False,
                arg="distortion",
            ),
            *self.mount_calibration(),
        ]


def _check_frame(frame: str) -> None:
    if frame not in _FRAMES:
        raise ValueError(f"frame must be one of {_FRAMES}, got {frame!r}")


def spherical_projection(points: Tensor, frame: str = "optical") -> Tensor:
    """(azimuth α, elevation ε) of the direction π_s(p) = p/‖p‖ of points.

    Convention (module docstring): α = atan2(left, forward), ε = atan2(up, ‖(forward,
    left)‖); in the optical frame (X right, Y down, Z forward) α = atan2(−X, Z) is
    positive to the left and ε = atan2(−Y, √(X² + Z²)) positive up. On the vertical
    axis (ρ < 1e-12) α is the placeholder 0 and ε = ±π/2 (0 at the origin), with zero
    gradients there instead of NaN.

    Args:
        points: ``(*B, 3)``, camera optical-frame (``frame="optical"``) or regular-frame
            (x forward, y left, z up; ``frame="regular"``) coordinates.
        frame: ``"optical"`` or ``"regular"``.

    Returns:
        ``(*B, 2)``: α ∈ (−π, π], ε ∈ [−π/2, π/2].
    """
    _check_frame(frame)
    if not isinstance(points, Tensor) or points.shape[-1:] != (3,):
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must have shape (*B, 3), got {shape}")
    if frame == "optical":
        forward, left, up = points[..., 2], -points[..., 0], -points[..., 1]
    else:
        forward, left, up = points.unbind(-1)
    rho2 = forward * forward + left * left
    pole = rho2 < _POLE
    azimuth = torch.atan2(
        torch.where(pole, torch.zeros_like(left), left),
        torch.where(pole, torch.ones_like(forward), forward),
    )
    rho = torch.sqrt(torch.where(pole, torch.ones_like(rho2), rho2))
    elevation = torch.where(pole, torch.sign(up) * (math.pi / 2), torch.atan2(up, rho))
    return torch.stack((azimuth, elevation), -1)


def spherical_direction(angles: Tensor, frame: str = "optical") -> Tensor:
    """The unit vector π_s of (α, ε): the inverse of :func:`spherical_projection`.

    Args:
        angles: (α, ε) ``(*B, 2)``.
        frame: ``"optical"`` or ``"regular"``, the frame of the result.

    Returns:
        ``(*B, 3)`` unit vectors.
    """
    _check_frame(frame)
    if not isinstance(angles, Tensor) or angles.shape[-1:] != (2,):
        shape = tuple(angles.shape) if isinstance(angles, Tensor) else type(angles).__name__
        raise ValueError(f"angles must have shape (*B, 2) (azimuth, elevation), got {shape}")
    azimuth, elevation = angles.unbind(-1)
    forward = torch.cos(elevation) * torch.cos(azimuth)
    left = torch.cos(elevation) * torch.sin(azimuth)
    up = torch.sin(elevation)
    if frame == "optical":
        return torch.stack((-left, -up, forward), -1)
    return torch.stack((forward, left, up), -1)
