"""Pinhole cameras: intrinsics, the pinhole projection with depth, and the RGB-D camera.

Camera frame: the optical frame (z forward, x right, y down). A point p_c = (X, Y, Z)
in front of the camera projects with the intrinsics K = [[f_x, s, c_x], [0, f_y, c_y],
[0, 0, 1]] to the pixel

    u = (f_x X + s Y)/Z + c_x,     v = f_y Y / Z + c_y,

and a depth camera also measures the depth Z, so z = (u, v, Z) with

    J = ∂z/∂p_c = [[f_x/Z, s/Z, −(f_x X + s Y)/Z²], [0, f_y/Z, −f_y Y/Z²], [0, 0, 1]]

(in camera coordinates, so it holds for any principal point). Its inverse, the mapping
function of the camera, is

    Z = depth,  Y = (v − c_y) Z / f_y,  X = ((u − c_x) − s (v − c_y)/f_y) Z / f_x.

:class:`PinholeDepthCamera` composes it with a mount (the robot→camera extrinsic, e.g.
from a URDF) and the robot's pose frame (:mod:`torchekf.models.landmark`): planar
(x, y, θ) by default, or any 3-D pose state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from torchekf.frames import PLANAR_POSE, Mount, stack_matrix
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.landmark import LandmarkSensor
from torchekf.parameters import Affine, Calibration, register_value

__all__ = [
    "CameraSensor",
    "PinholeIntrinsics",
    "PinholeDepthCamera",
    "as_intrinsics",
    "image_geometry",
    "project_pinhole_depth",
    "safe_depth",
    "unproject_pinhole_depth",
]


class PinholeIntrinsics(nn.Module):
    """Intrinsics K = [[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]], learnable and well scaled.

    Learnable parameters are dimensionless and of order one, so one optimiser step size
    suits them and the log-stds alike: f = f_nominal · (1 + a) and
    c = c_nominal + ``principal_point_scale`` · b (default 100 px), s likewise.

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
        register_value(self, "focal_scale", torch.zeros(2, dtype=dtype), self.learnable)
        register_value(self, "center_offset", torch.zeros(2, dtype=dtype), self.learnable)
        # A 1-vector, not a scalar: torch.compile restarts its analysis of a compiled
        # step once for every 0-d float64 tensor the step reads (a cold compile of the
        # default scenario's training step: 58 s instead of 72 s without that restart).
        register_value(self, "skew_offset", torch.zeros(1, dtype=dtype), self.learn_skew)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # Files and checkpoints written before the skew offset became a 1-vector hold it
        # as a scalar.
        key = prefix + "skew_offset"
        if key in state_dict and state_dict[key].dim() == 0:
            state_dict[key] = state_dict[key].reshape(1)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def values(self) -> Tensor:
        """(f_x, f_y, c_x, c_y, s), shape ``(5,)``."""
        f = Affine(self.nominal[:2], self.nominal[:2])(self.focal_scale)
        c = Affine(self.nominal[2:4], self.principal_point_scale)(self.center_offset)
        s = Affine(self.nominal[4], self.principal_point_scale)(self.skew_offset)
        return torch.cat((f, c, s))

    def matrix(self) -> Tensor:
        """K, shape ``(3, 3)``."""
        fx, fy, cx, cy, s = self.values().unbind()
        zero, one = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack(
            (torch.stack((fx, s, cx)), torch.stack((zero, fy, cy)), torch.stack((zero, zero, one)))
        )

    def calibration(self) -> list[Calibration]:
        """f_x, f_y (errors in per cent), c_x, c_y and the skew s (errors in pixels)."""
        fx, fy, cx, cy, s = self.values().unbind()
        return [
            Calibration("fx", fx, "px", self.learnable),
            Calibration("fy", fy, "px", self.learnable),
            Calibration("cx", cx, "px", self.learnable, relative_error=False),
            Calibration("cy", cy, "px", self.learnable, relative_error=False),
            Calibration("skew", s, "px", self.learn_skew, relative_error=False),
        ]

    def spec(self) -> dict:
        fx, fy, cx, cy, s = self.values().detach().tolist()
        return {
            "fx": fx,
            "fy": fy,
            "cx": cx,
            "cy": cy,
            "skew": s,
            "learnable": self.learnable,
            "learn_skew": self.learn_skew,
        }


_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "skew", "learnable", "learn_skew")


def as_intrinsics(
    intrinsics: PinholeIntrinsics | Mapping,
    learn_intrinsics: bool | None = None,
    learn_skew: bool | None = None,
) -> PinholeIntrinsics:
    """A :class:`PinholeIntrinsics` from itself or from its ``spec()`` mapping.

    Args:
        intrinsics: a ``PinholeIntrinsics`` or a mapping ``{fx, fy, cx, cy[, skew,
            learnable, learn_skew]}``.
        learn_intrinsics, learn_skew: for a mapping, the flags of the new object (default:
            the mapping's, else True / False); for an object, None or its own flags (a
            contradiction is an error, not silently ignored).

    Returns:
        The intrinsics.
    """
    if isinstance(intrinsics, PinholeIntrinsics):
        actual = {"learn_intrinsics": intrinsics.learnable, "learn_skew": intrinsics.learn_skew}
    elif isinstance(intrinsics, Mapping):
        unknown = set(intrinsics) - set(_INTRINSIC_KEYS)
        missing = {"fx", "fy", "cx", "cy"} - set(intrinsics)
        if unknown or missing:
            raise ValueError(
                "intrinsics mapping needs keys fx, fy, cx, cy (optionally skew, learnable, "
                f"learn_skew); missing {sorted(missing)}, unknown {sorted(unknown)}"
            )
        actual = {
            "learn_intrinsics": intrinsics.get("learnable"),
            "learn_skew": intrinsics.get("learn_skew"),
        }
    else:
        raise ValueError(
            "intrinsics must be a PinholeIntrinsics or a mapping {fx, fy, cx, cy[, skew]}, "
            f"got {type(intrinsics).__name__}"
        )
    for name, flag in (("learn_intrinsics", learn_intrinsics), ("learn_skew", learn_skew)):
        if flag is not None and actual[name] is not None and bool(flag) != bool(actual[name]):
            raise ValueError(
                f"{name}={flag!r} contradicts the given intrinsics ({actual[name]}); "
                "set it in one place"
            )
    if isinstance(intrinsics, PinholeIntrinsics):
        return intrinsics

    def flag(given, own, default: bool) -> bool:
        return bool(given if given is not None else own if own is not None else default)

    return PinholeIntrinsics(
        float(intrinsics["fx"]),
        float(intrinsics["fy"]),
        float(intrinsics["cx"]),
        float(intrinsics["cy"]),
        float(intrinsics.get("skew", 0.0)),
        learnable=flag(learn_intrinsics, actual["learn_intrinsics"], True),
        learn_skew=flag(learn_skew, actual["learn_skew"], False),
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


def safe_depth(depth: Tensor, min_depth: float) -> Tensor:
    """Z where Z > ``min_depth``, else the placeholder 1 (finite values and gradients for
    points that the sensor masks). Args: depth ``(*S)``. Returns ``(*S)``."""
    return torch.where(depth > min_depth, depth, torch.ones_like(depth))


def project_pinhole_depth(
    points: Tensor, intrinsics: Tensor, min_depth: float
) -> tuple[Tensor, Tensor]:
    """(u, v, depth) of camera-frame points and J = ∂(u, v, depth)/∂p_c (module docstring).

    Args:
        points: p_c = (X, Y, Z) ``(*S, 3)``.
        intrinsics: (f_x, f_y, c_x, c_y, s) ``(5,)``.
        min_depth: below it the placeholder Z = 1 is used (:func:`safe_depth`).

    Returns:
        ``(z (*S, 3), J (*S, 3, 3))``.
    """
    fx, fy, cx, cy, s = intrinsics.unbind(-1)
    x, y, depth = points.unbind(-1)
    inv = 1.0 / safe_depth(depth, min_depth)
    u_c = (fx * x + s * y) * inv
    v_c = fy * y * inv
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    jac = stack_matrix(
        [[fx * inv, s * inv, -u_c * inv], [zero, fy * inv, -v_c * inv], [zero, zero, one]]
    )
    return torch.stack((u_c + cx, v_c + cy, depth), -1), jac


def unproject_pinhole_depth(measurement: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Camera-frame points from (u, v, depth) and J_g = ∂p_c/∂(u, v, depth).

    Args:
        measurement: ``(*S, 3)``.
        intrinsics: (f_x, f_y, c_x, c_y, s) ``(5,)``.

    Returns:
        ``(p_c (*S, 3), J_g (*S, 3, 3))``.
    """
    fx, fy, cx, cy, s = intrinsics.unbind(-1)
    u, v, depth = measurement.unbind(-1)
    y_n = (v - cy) / fy
    x_n = ((u - cx) - s * y_n) / fx
    zero, one = torch.zeros_like(u), torch.ones_like(u)
    jac = stack_matrix(
        [[depth / fx, -s * depth / (fx * fy), x_n], [zero, depth / fy, y_n], [zero, zero, one]]
    )
    return torch.stack((x_n * depth, y_n * depth, depth), -1), jac


class CameraSensor(LandmarkSensor, register=False):
    """A camera measuring K landmarks: intrinsics, image size, depth range and a mount.

    ``point_valid``: Z > the minimum depth; ``point_visible``: within the depth range and
    inside the image (0 ≤ u < width, 0 ≤ v < height).

    Args:
        landmarks: the map, world points m_k ``(K, 3)``; None for no map (EKF-SLAM:
            the landmarks come from the state; give ``num_landmarks``).
        intrinsics: a :class:`PinholeIntrinsics` or its mapping ``{fx, fy, cx, cy[, skew]}``.
        extrinsic: M ``(4, 4)`` with p_cam = M · p_body (e.g. from a URDF); default I.
        image_size: (width, height) in pixels.
        depth_range: (min, max) depth Z in meters at which the sensor returns a point.
        learn_intrinsics, learn_skew: see :func:`as_intrinsics`.
        learn_extrinsic: learn the camera's position and a rotation correction.
        state_space: the body state (default ``default_state_space``; planar (x, y, θ)
            or any 3-D pose).
        num_landmarks: K without a map.
    """

    def __init__(
        self,
        landmarks,
        intrinsics: PinholeIntrinsics | Mapping,
        extrinsic=None,
        image_size: Sequence[float] = (640, 480),
        depth_range: Sequence[float] = (0.1, 20.0),
        learn_intrinsics: bool | None = None,
        learn_skew: bool | None = None,
        learn_extrinsic: bool = False,
        state_space: Manifold | Mapping | None = None,
        num_landmarks: int | None = None,
    ) -> None:
        super().__init__()
        self.image_size, self.depth_range = image_geometry(image_size, depth_range)
        self.intrinsics = as_intrinsics(intrinsics, learn_intrinsics, learn_skew)
        mount = Mount(extrinsic, learn_translation=learn_extrinsic, learn_rotation=learn_extrinsic)
        self._setup(landmarks, mount, state_space, num_landmarks=num_landmarks)

    def point_valid(self, points: Tensor) -> Tensor:
        return points[..., 2] > self.depth_range[0]

    def in_image(self, u: Tensor, v: Tensor) -> Tensor:
        """0 ≤ u < width and 0 ≤ v < height, bool ``(*S)``."""
        width, height = self.image_size
        return (u >= 0) & (u < width) & (v >= 0) & (v < height)

    def point_visible(self, points: Tensor, measurement: Tensor) -> Tensor:
        depth = points[..., 2]
        return (
            (depth > self.depth_range[0])
            & (depth < self.depth_range[1])
            & self.in_image(measurement[..., 0], measurement[..., 1])
        )

    def calibration(self) -> list[Calibration]:
        return self.intrinsics.calibration() + self.mount_calibration()

    def export_tensors(self) -> dict[str, Tensor]:
        """``intrinsics`` (f_x, f_y, c_x, c_y, s), ``K`` (3 × 3) and the ``extrinsic``."""
        return {
            "intrinsics": self.intrinsics.values(),
            "K": self.intrinsics.matrix(),
            **super().export_tensors(),
        }


class PinholeDepthCamera(CameraSensor):
    """Pixel (u, v) and depth of K landmarks (module docstring), e.g. an RGB-D camera;
    on a planar robot by default. Arguments: see :class:`CameraSensor`."""

    default_state_space = PLANAR_POSE
    measurement_space = VectorSpace(3)
    measurement_names = ("u", "v", "depth")

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        return project_pinhole_depth(points, self.intrinsics.values(), self.depth_range[0])

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        return unproject_pinhole_depth(measurement, self.intrinsics.values())
