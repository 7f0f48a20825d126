"""Pinhole camera with depth on a planar robot (Camera-EKF note).

Chain of frames: world → robot → camera (REP-103 optical frame: z forward, x right,
y down).

    p_r = R(θ)ᵀ (m − t),          t = (x, y, 0), R(θ) the yaw rotation     (world → robot)
    p_c = M_rc [p_r; 1],          M_rc the 4×4 robot→camera extrinsic       (robot → camera)
    u = (f_x X + s Y)/Z + c_x,  v = f_y Y / Z + c_y,  depth = Z              (projection)

The measurement Jacobian is the chain rule H = J_c · R_rc · J_r (Camera-EKF eq. (20),
written directly in camera coordinates so that c_x, c_y ≠ 0 are handled):

    J_c = [[f_x/Z, s/Z, −(f_x X + s Y)/Z²], [0, f_y/Z, −f_y Y/Z²], [0, 0, 1]].

The inverse "mapping function" (Camera-EKF §4) lifts (u, v, depth) back to the world.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from torchekf.extrinsics import check_transform
from torchekf.lie import se3
from torchekf.manifolds import VectorSpace
from torchekf.models.base import ObservationModel, check_landmarks
from torchekf.models.diffdrive import PLANAR_POSE
from torchekf.parameters import register_value

__all__ = [
    "PinholeIntrinsics",
    "PinholeDepthCamera",
    "as_intrinsics",
    "image_geometry",
    "planar_sensor_points",
    "planar_sensor_to_world",
    "project_with_depth",
    "yaw_rotation",
]

_MIN_DEPTH = 1e-6


class PinholeIntrinsics(nn.Module):
    """Intrinsics K = [[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]], learnable and well scaled.

    Learnable parameters are dimensionless and of order one, so one optimiser step size
    suits them and the log-stds alike: f = f_nominal · (1 + a) and
    c = c_nominal + ``principal_point_scale`` · b (default 100 px).

    Args:
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels.
        skew: s in pixels.
        learnable: learn f_x, f_y, c_x, c_y.
        learn_skew: learn s too.
        principal_point_scale: pixels per unit of the principal-point parameter.
    """

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        skew: float = 0.0,
        *,
        learnable: bool = True,
        learn_skew: bool = False,
        principal_point_scale: float = 100.0,
    ) -> None:
        super().__init__()
        for name, value in (("fx", fx), ("fy", fy)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be > 0 (pixels), got {value!r}")
        self.learnable = bool(learnable)
        self.learn_skew = bool(learn_skew)
        self.principal_point_scale = float(principal_point_scale)
        dtype = torch.get_default_dtype()
        self.register_buffer("nominal", torch.tensor([fx, fy, cx, cy, skew], dtype=dtype))
        focal = torch.zeros(2, dtype=dtype)
        center = torch.zeros(2, dtype=dtype)
        skew_offset = torch.zeros((), dtype=dtype)
        register_value(self, "focal_scale", focal, self.learnable)
        register_value(self, "center_offset", center, self.learnable)
        register_value(self, "skew_offset", skew_offset, self.learn_skew)

    def values(self) -> Tensor:
        """(f_x, f_y, c_x, c_y, s), shape ``(5,)``."""
        f = self.nominal[:2] * (1.0 + self.focal_scale)
        c = self.nominal[2:4] + self.principal_point_scale * self.center_offset
        s = self.nominal[4] + self.principal_point_scale * self.skew_offset
        return torch.cat((f, c, s[None]))

    def matrix(self) -> Tensor:
        """K, shape ``(3, 3)``."""
        fx, fy, cx, cy, s = self.values().unbind()
        zero, one = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack(
            (torch.stack((fx, s, cx)), torch.stack((zero, fy, cy)), torch.stack((zero, zero, one)))
        )

    def spec(self) -> dict:
        fx, fy, cx, cy, s = self.values().detach().tolist()
        return {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "skew": s}


_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "skew")


def as_intrinsics(
    intrinsics: PinholeIntrinsics | Mapping,
    learn_intrinsics: bool | None = None,
    learn_skew: bool | None = None,
) -> PinholeIntrinsics:
    """A :class:`PinholeIntrinsics` from itself or from its ``spec()`` mapping.

    Args:
        intrinsics: a ``PinholeIntrinsics`` or a mapping ``{fx, fy, cx, cy[, skew]}``.
        learn_intrinsics, learn_skew: for a mapping, the flags of the new object (default
            True / False); for an object, None or its own flags (a contradiction is an
            error, not silently ignored).

    Returns:
        The intrinsics.
    """
    if isinstance(intrinsics, PinholeIntrinsics):
        for name, flag, actual in (
            ("learn_intrinsics", learn_intrinsics, intrinsics.learnable),
            ("learn_skew", learn_skew, intrinsics.learn_skew),
        ):
            if flag is not None and bool(flag) != actual:
                raise ValueError(
                    f"{name}={flag!r} contradicts the given PinholeIntrinsics ({actual}); "
                    "set it on the PinholeIntrinsics or pass a mapping"
                )
        return intrinsics
    if isinstance(intrinsics, Mapping):
        unknown = set(intrinsics) - set(_INTRINSIC_KEYS)
        missing = {"fx", "fy", "cx", "cy"} - set(intrinsics)
        if unknown or missing:
            raise ValueError(
                "intrinsics mapping needs keys fx, fy, cx, cy (and optionally skew); "
                f"missing {sorted(missing)}, unknown {sorted(unknown)}"
            )
        return PinholeIntrinsics(
            float(intrinsics["fx"]),
            float(intrinsics["fy"]),
            float(intrinsics["cx"]),
            float(intrinsics["cy"]),
            float(intrinsics.get("skew", 0.0)),
            learnable=True if learn_intrinsics is None else bool(learn_intrinsics),
            learn_skew=False if learn_skew is None else bool(learn_skew),
        )
    raise ValueError(
        "intrinsics must be a PinholeIntrinsics or a mapping {fx, fy, cx, cy[, skew]}, "
        f"got {type(intrinsics).__name__}"
    )


def project_with_depth(points: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """(u, v, depth) of camera-frame points and the Jacobian ∂(u, v, depth)/∂p_c.

    Points with Z ≤ 1e-6 are projected as if Z = 1 (finite values; callers mask them).

    Args:
        points: p_c = (X, Y, Z), ``(*B, 3)``.
        intrinsics: (f_x, f_y, c_x, c_y, s), ``(5,)``.

    Returns:
        ``(z (*B, 3), J_c (*B, 3, 3))``.
    """
    fx, fy, cx, cy, s = intrinsics.unbind(-1)
    x, y, depth = points.unbind(-1)
    z = torch.where(depth > _MIN_DEPTH, depth, torch.ones_like(depth))
    inv = 1.0 / z
    u = (fx * x + s * y) * inv + cx
    v = fy * y * inv + cy
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    jac = torch.stack(
        (
            torch.stack((fx * inv, s * inv, -(fx * x + s * y) * inv * inv), -1),
            torch.stack((zero, fy * inv, -fy * y * inv * inv), -1),
            torch.stack((zero, zero, one), -1),
        ),
        -2,
    )
    return torch.stack((u, v, depth), -1), jac


def yaw_rotation(theta: Tensor) -> Tensor:
    """R(θ) about z. Args: theta ``(*B,)``. Returns ``(*B, 3, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack(
        (
            torch.stack((c, -s, zero), -1),
            torch.stack((s, c, zero), -1),
            torch.stack((zero, zero, one), -1),
        ),
        -2,
    )


def image_geometry(
    image_size: Sequence[float], depth_range: Sequence[float]
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Validate a camera's image size (width, height) > 0 and depth range 0 < min < max.

    Returns:
        ``((width, height), (min, max))`` as floats.
    """
    if len(image_size) != 2 or not all(
        math.isfinite(float(s)) and float(s) > 0 for s in image_size
    ):
        raise ValueError(f"image_size must be (width, height) > 0, got {image_size!r}")
    if len(depth_range) != 2 or not 0 < float(depth_range[0]) < float(depth_range[1]):
        raise ValueError(f"depth_range must be (min, max) with 0 < min < max, got {depth_range!r}")
    return (float(image_size[0]), float(image_size[1])), (
        float(depth_range[0]),
        float(depth_range[1]),
    )


def planar_sensor_points(
    state: Tensor, landmarks: Tensor, extrinsic: Tensor
) -> tuple[Tensor, Tensor]:
    """World landmarks in the frame of a sensor on a planar robot, and their Jacobian.

    p_r = R(θ)ᵀ (m − t) with t = (x, y, 0), p_s = M [p_r; 1]; ∂p_s/∂(x, y, θ) = R_M ∂p_r,
    ∂p_r/∂(x, y) = −R(θ)ᵀ e_{x,y} and ∂p_r/∂θ = (p_r,y, −p_r,x, 0). Written with
    elementwise ops: B·K tiny 3×3 matmuls are slow on CPU.

    Args:
        state: (x, y, θ) ``(*B, 3)``.
        landmarks: m ``(K, 3)`` or per sample ``(B, K', 3)``.
        extrinsic: M ``(4, 4)`` with p_s = M · p_r.

    Returns:
        ``(p_s (*B, K, 3), ∂p_s/∂(x, y, θ) (*B, K, 3, 3))``.
    """
    c, s = torch.cos(state[..., 2:3]), torch.sin(state[..., 2:3])
    dx = landmarks[..., 0] - state[..., 0:1]
    dy = landmarks[..., 1] - state[..., 1:2]
    x_r, y_r = c * dx + s * dy, -s * dx + c * dy
    p_r = torch.stack((x_r, y_r, landmarks[..., 2].expand_as(x_r)), -1)
    rot, trans = extrinsic[:3, :3], extrinsic[:3, 3]
    zero = torch.zeros_like(x_r)
    jac_r = torch.stack(
        (
            torch.stack((-c.expand_as(x_r), -s.expand_as(x_r), y_r), -1),
            torch.stack((s.expand_as(x_r), -c.expand_as(x_r), -x_r), -1),
            torch.stack((zero, zero, zero), -1),
        ),
        -2,
    )
    return p_r @ rot.T + trans, torch.einsum("ij,...jk->...ik", rot, jac_r)


def planar_sensor_to_world(state: Tensor, points: Tensor, extrinsic: Tensor) -> Tensor:
    """Inverse of :func:`planar_sensor_points`: p_r = M⁻¹ [p_s; 1], m = R(θ) p_r + t.

    Args:
        state: (x, y, θ) ``(*B, 3)``.
        points: p_s ``(*B, K, 3)``.
        extrinsic: M ``(4, 4)``.

    Returns:
        World points ``(*B, K, 3)``.
    """
    inv = se3.inverse(extrinsic)
    p_r = points @ inv[:3, :3].T + inv[:3, 3]
    rot = yaw_rotation(state[..., 2])[..., None, :, :]
    trans = torch.cat((state[..., :2], torch.zeros_like(state[..., :1])), -1)[..., None, :]
    return (rot @ p_r[..., None])[..., 0] + trans


class PinholeDepthCamera(ObservationModel):
    """Pixel (u, v) and depth of K known world landmarks seen from a planar robot.

    Args:
        landmarks: world points m_k, ``(K, 3)``.
        intrinsics: a :class:`PinholeIntrinsics` or its mapping ``{fx, fy, cx, cy[, skew]}``.
        extrinsic: M_rc ``(4, 4)`` with p_cam = M_rc · p_robot.
        image_size: (width, height) in pixels; a pixel is inside when 0 ≤ u < width and
            0 ≤ v < height.
        depth_range: (min, max) depth in meters at which the sensor returns a point.
        learn_intrinsics, learn_skew: see :func:`as_intrinsics`.
    """

    def __init__(
        self,
        landmarks,
        intrinsics: PinholeIntrinsics | Mapping,
        extrinsic,
        image_size: Sequence[float] = (640, 480),
        depth_range: Sequence[float] = (0.1, 20.0),
        learn_intrinsics: bool | None = None,
        learn_skew: bool | None = None,
    ) -> None:
        super().__init__()
        lm = check_landmarks(landmarks)
        self.image_size, self.depth_range = image_geometry(image_size, depth_range)
        self.register_buffer("landmarks", lm)
        self.register_buffer("extrinsic", check_transform(extrinsic, "extrinsic").to(lm.dtype))
        self.intrinsics = as_intrinsics(intrinsics, learn_intrinsics, learn_skew)
        self.state_space = PLANAR_POSE
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("u", "v", "depth")
        self.num_landmarks = lm.shape[0]

    def _landmarks(self, index: Tensor | None) -> Tensor:
        return self.landmarks if index is None else self.landmarks[index]

    def camera_points(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Landmarks in the camera frame and ∂p_c/∂(x, y, θ).

        Args:
            state: ``(*B, 3)``.
            index: optional landmark indices ``(B, K')``.

        Returns:
            ``(p_c (*B, K, 3), ∂p_c/∂x (*B, K, 3, 3))`` (K' landmarks with ``index``).
        """
        return planar_sensor_points(state, self._landmarks(index), self.extrinsic)

    def forward(self, state: Tensor) -> Tensor:
        p_c, _ = self.camera_points(state)
        return project_with_depth(p_c, self.intrinsics.values())[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        p_c, jac_p = self.camera_points(state, index)
        z, _ = project_with_depth(p_c, self.intrinsics.values())
        # H = J_c ∂p_c/∂x row by row (J_c's zeros skipped; no B·K tiny matmuls):
        # H_u = (f_x P_X + s P_Y − (u − c_x) P_Z)/Z, H_v = (f_y P_Y − (v − c_y) P_Z)/Z, H_d = P_Z.
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        depth = p_c[..., 2]
        inv = (1.0 / torch.where(depth > _MIN_DEPTH, depth, torch.ones_like(depth)))[..., None]
        rows_x, rows_y, rows_z = jac_p.unbind(-2)
        h_u = (fx * rows_x + s * rows_y - (z[..., 0:1] - cx) * rows_z) * inv
        h_v = (fy * rows_y - (z[..., 1:2] - cy) * rows_z) * inv
        return z, torch.stack((h_u, h_v, rows_z), -2)

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Landmarks in front of the camera at the estimate (depth > the minimum depth)."""
        p_c, _ = self.camera_points(state, index)
        return p_c[..., 2] > self.depth_range[0]

    def visible(self, state: Tensor) -> Tensor:
        """In front, within the depth range and inside the image."""
        p_c, _ = self.camera_points(state)
        z, _ = project_with_depth(p_c, self.intrinsics.values())
        depth = p_c[..., 2]
        width, height = self.image_size
        return (
            (depth > self.depth_range[0])
            & (depth < self.depth_range[1])
            & (z[..., 0] >= 0)
            & (z[..., 0] < width)
            & (z[..., 1] >= 0)
            & (z[..., 1] < height)
        )

    def inverse(self, state: Tensor, measurement: Tensor) -> Tensor:
        """The mapping function: world points from (u, v, depth) seen at ``state``.

        Z = depth, Y = (v − c_y) Z / f_y, X = (u − c_x − s Y/Z) Z / f_x,
        p_r = R_rcᵀ (p_c − t_rc), m = R(θ) p_r + t.

        Args:
            state: ``(*B, 3)``.
            measurement: ``(*B, K, 3)``.

        Returns:
            World points ``(*B, K, 3)``.
        """
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        u, v, depth = measurement.unbind(-1)
        y = (v - cy) * depth / fy
        x = (u - cx) * depth / fx - s * y / fx
        return planar_sensor_to_world(state, torch.stack((x, y, depth), -1), self.extrinsic)

    def spec(self) -> dict:
        return {
            "class": "PinholeDepthCamera",
            "intrinsics": self.intrinsics.spec(),
            "learn_intrinsics": self.intrinsics.learnable,
            "learn_skew": self.intrinsics.learn_skew,
            "extrinsic": self.extrinsic.tolist(),
            "landmarks": self.landmarks.tolist(),
            "image_size": list(self.image_size),
            "depth_range": list(self.depth_range),
        }
