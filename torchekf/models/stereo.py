"""Rectified stereo camera on a 3-D pose (lecture "Stereo Camera Model").

State: the body pose T = (R, p) ∈ SE(3) (world ← body), alone or first in a product
space, as in :mod:`torchekf.models.pose_sensors`. Chain of frames: world → body → left
camera (REP-103 optical frame: z forward, x right, y down):

    q   = Rᵀ(m − p)                                   (world → body)
    p_c = M_R q + M_t = (X, Y, Z)                     (body → left camera, p_c = M p_body)
    u_L = (f_x X + s Y)/Z + c_x,  v_L = f_y Y/Z + c_y (left pixel)
    u_R = (f_x (X − b) + s Y)/Z + c_x,  v_R = v_L     (right camera at +b along x)
    d   = u_L − u_R = f_x b / Z                       (disparity)

The measurement is z = (u_L, v_L, d). The lecture's d = "u_L u_R = ½ f s_u b" lost the
minus sign and the depth: d = u_L − u_R = f s_u b / z (f_x = f s_u here); the skew s
cancels in d. The right camera sits at +b along the left camera's x axis (the lecture's
z_R = K π(R_cᵀ(m − p_c) − b e₁)), so d > 0 for points in front.

Jacobian w.r.t. the pose tangent ξ = (v, ω) (right perturbation), with P_X, P_Y, P_Z the
rows of ∂p_c/∂ξ = M_R [−I, q^] (see :mod:`torchekf.models.pose_sensors`):

    H_u = (f_x P_X + s P_Y − (u_L − c_x) P_Z)/Z
    H_v = (f_y P_Y − (v_L − c_y) P_Z)/Z
    H_d = −d P_Z / Z

The baseline b > 0 is learnable as log b; the intrinsics are a
:class:`~torchekf.models.camera.PinholeIntrinsics` (learnable, well scaled). Where
Z ≤ the minimum depth the prediction uses the placeholder Z = 1 (finite values and
gradients; ``valid`` is false there and the filter masks it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from torchekf.extrinsics import check_transform
from torchekf.lie import se3
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.base import check_landmarks
from torchekf.models.camera import PinholeIntrinsics, as_intrinsics, image_geometry
from torchekf.models.pose_sensors import PoseObservationModel
from torchekf.parameters import register_value

__all__ = ["PoseCamera", "StereoCamera"]


class PoseCamera(PoseObservationModel):
    """Shared geometry of cameras on an SE(3) pose: landmarks, intrinsics, extrinsic M,
    image size and depth range; ``valid`` is Z > min depth.

    Args:
        landmarks: world points m_k, ``(K, 3)``.
        intrinsics: a :class:`PinholeIntrinsics` or a mapping ``{fx, fy, cx, cy[, skew]}``.
        extrinsic: M ``(4, 4)`` with p_cam = M p_body (default identity: the state is the
            pose of the camera's optical frame, as in the lecture).
        image_size: (width, height) in pixels; inside when 0 ≤ u < width, 0 ≤ v < height.
        depth_range: (min, max) depth Z in meters at which the sensor returns a point.
        learn_intrinsics, learn_skew: see :func:`as_intrinsics`.
        state_space: ``SE3Space()`` (default), a ``ProductSpace`` with the pose first or
            with components ``p`` (ℝ³) and ``R`` (SO3Space), or the spec of one
            (:func:`~torchekf.models.pose_sensors.pose_state_space`).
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
        state_space: Manifold | Mapping | None = None,
    ) -> None:
        super().__init__()
        lm = check_landmarks(landmarks)
        if extrinsic is None:
            extrinsic = torch.eye(4, dtype=lm.dtype)
        self.image_size, self.depth_range = image_geometry(image_size, depth_range)
        self.register_buffer("landmarks", lm)
        self.register_buffer("extrinsic", check_transform(extrinsic, "extrinsic").to(lm.dtype))
        self.intrinsics = as_intrinsics(intrinsics, learn_intrinsics, learn_skew)
        self._set_state_space(state_space)
        self.num_landmarks = lm.shape[0]

    def _landmarks(self, index: Tensor | None) -> Tensor:
        return self.landmarks if index is None else self.landmarks[index]

    def camera_points(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Landmarks in the (left) camera frame and ∂p_c/∂ξ.

        Args:
            state: ``(*B, n)``.
            index: optional landmark indices ``(B, K')``.

        Returns:
            ``(p_c (*B, K, 3), ∂p_c/∂ξ (*B, K, 3, 6))`` (K' landmarks with ``index``).
        """
        return self.sensor_points(state, self._landmarks(index), self.extrinsic)

    def safe_depth(self, p_c: Tensor) -> Tensor:
        """Z where Z > min depth, else the placeholder 1. Args: ``(*B, K, 3)``."""
        depth = p_c[..., 2]
        return torch.where(depth > self.depth_range[0], depth, torch.ones_like(depth))

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Landmarks in front of the camera at the estimate (Z > the minimum depth)."""
        p_c, _ = self.camera_points(state, index)
        return p_c[..., 2] > self.depth_range[0]

    def _in_front(self, p_c: Tensor) -> Tensor:
        depth = p_c[..., 2]
        return (depth > self.depth_range[0]) & (depth < self.depth_range[1])

    def _inside(self, u: Tensor, v: Tensor) -> Tensor:
        width, height = self.image_size
        return (u >= 0) & (u < width) & (v >= 0) & (v < height)

    def _lift(self, state: Tensor, p_c: Tensor) -> Tensor:
        """World points m = R M⁻¹(p_c) + p from camera-frame points ``(*B, K, 3)``."""
        rot, pos = self.pose(state)
        inv = se3.inverse(self.extrinsic)
        q = p_c @ inv[:3, :3].T + inv[:3, 3]
        return torch.einsum("...ij,...kj->...ki", rot, q) + pos[..., None, :]

    def _spec_camera(self) -> dict:
        return {
            "landmarks": self.landmarks.tolist(),
            "intrinsics": self.intrinsics.spec(),
            "learn_intrinsics": self.intrinsics.learnable,
            "learn_skew": self.intrinsics.learn_skew,
            "extrinsic": self.extrinsic.tolist(),
            "image_size": list(self.image_size),
            "depth_range": list(self.depth_range),
            "state_space": self._spec_state_space(),
        }


class StereoCamera(PoseCamera):
    """(u_L, v_L, disparity) of K known landmarks seen by a rectified stereo pair.

    See the module docstring for the model and its Jacobian. ``valid``: Z > min depth;
    ``visible``: within the depth range and inside the image in BOTH cameras
    (u_R = u_L − d).

    Args:
        landmarks: world points m_k, ``(K, 3)``.
        intrinsics: a :class:`PinholeIntrinsics` or a mapping ``{fx, fy, cx, cy[, skew]}``
            (shared by both rectified cameras).
        baseline: b > 0 in meters, the right camera's offset along the left camera's x.
        extrinsic: M ``(4, 4)``, body → LEFT camera (p_cam = M p_body); default identity.
        image_size, depth_range: as for :class:`PoseCamera`.
        learn_baseline: learn log b.
        learn_intrinsics, learn_skew: see :func:`as_intrinsics`.
        state_space: ``SE3Space()`` (default), a ``ProductSpace`` with the pose first or
            with components ``p`` (ℝ³) and ``R`` (SO3Space), or the spec of one
            (:func:`~torchekf.models.pose_sensors.pose_state_space`).
    """

    def __init__(
        self,
        landmarks,
        intrinsics: PinholeIntrinsics | Mapping,
        baseline: float,
        extrinsic=None,
        image_size: Sequence[float] = (640, 480),
        depth_range: Sequence[float] = (0.1, 20.0),
        learn_baseline: bool = True,
        learn_intrinsics: bool | None = None,
        learn_skew: bool | None = None,
        state_space: Manifold | Mapping | None = None,
    ) -> None:
        super().__init__(
            landmarks,
            intrinsics,
            extrinsic,
            image_size,
            depth_range,
            learn_intrinsics,
            learn_skew,
            state_space,
        )
        try:
            b = float(baseline)
        except (TypeError, ValueError):
            raise ValueError(f"baseline must be a number > 0 (meters), got {baseline!r}") from None
        if not (math.isfinite(b) and b > 0):
            raise ValueError(f"baseline must be a finite number > 0 (meters), got {baseline!r}")
        log_b = torch.tensor(math.log(b), dtype=self.landmarks.dtype)
        self.learn_baseline = bool(learn_baseline)
        register_value(self, "log_baseline", log_b, self.learn_baseline)
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("u", "v", "disparity")

    @property
    def baseline(self) -> Tensor:
        """b = exp(log b), a 0-d tensor (in the graph)."""
        return torch.exp(self.log_baseline)

    def _measure(self, p_c: Tensor) -> tuple[Tensor, Tensor]:
        """``(z (*B, K, 3), 1/Z (*B, K))`` with the safe depth."""
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        x, y = p_c[..., 0], p_c[..., 1]
        inv = 1.0 / self.safe_depth(p_c)
        u = (fx * x + s * y) * inv + cx
        v = fy * y * inv + cy
        d = fx * self.baseline * inv
        return torch.stack((u, v, d), -1), inv

    def forward(self, state: Tensor) -> Tensor:
        """z = (u_L, v_L, d), ``(*B, K, 3)``. Args: state ``(*B, n)``."""
        p_c, _ = self.camera_points(state)
        return self._measure(p_c)[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, K, 3), H (*B, K, 3, d))``; only the K' landmarks ``index`` when given."""
        p_c, jac_p = self.camera_points(state, index)
        z, inv = self._measure(p_c)
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        inv = inv[..., None]
        rows_x, rows_y, rows_z = jac_p.unbind(-2)
        h_u = (fx * rows_x + s * rows_y - (z[..., 0:1] - cx) * rows_z) * inv
        h_v = (fy * rows_y - (z[..., 1:2] - cy) * rows_z) * inv
        h_d = -z[..., 2:3] * rows_z * inv
        return z, self.embed(torch.stack((h_u, h_v, h_d), -2), self.pose(state)[0])

    def stereo_pixels(self, state: Tensor) -> Tensor:
        """The lecture's four-row model (u_L, v_L, u_R, v_R), ``(*B, K, 4)``.

        u_R and v_R are computed by projecting p_c − b e₁ (not from d), so this checks
        the disparity formula.
        """
        p_c, _ = self.camera_points(state)
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        x, y = p_c[..., 0], p_c[..., 1]
        inv = 1.0 / self.safe_depth(p_c)
        x_r = x - self.baseline
        return torch.stack(
            (
                (fx * x + s * y) * inv + cx,
                fy * y * inv + cy,
                (fx * x_r + s * y) * inv + cx,
                fy * y * inv + cy,
            ),
            -1,
        )

    def visible(self, state: Tensor) -> Tensor:
        """Within the depth range and inside the image of both cameras."""
        p_c, _ = self.camera_points(state)
        z, _ = self._measure(p_c)
        u, v, d = z.unbind(-1)
        return self._in_front(p_c) & self._inside(u, v) & self._inside(u - d, v)

    def inverse(self, state: Tensor, measurement: Tensor) -> Tensor:
        """World points from (u_L, v_L, d) seen at ``state`` (triangulation).

        Z = f_x b / d, Y = (v − c_y) Z / f_y, X = (u − c_x − s Y/Z) Z / f_x,
        m = R M⁻¹(X, Y, Z) + p. A disparity d ≤ 0 (a point at or beyond infinity) is
        lifted with the placeholder d = 1 px (finite; callers mask it).

        Args:
            state: ``(*B, n)``.
            measurement: ``(*B, K, 3)``.

        Returns:
            World points ``(*B, K, 3)``.
        """
        fx, fy, cx, cy, s = self.intrinsics.values().unbind(-1)
        u, v, d = measurement.unbind(-1)
        d = torch.where(d > 0, d, torch.ones_like(d))
        depth = fx * self.baseline / d
        y = (v - cy) * depth / fy
        x = (u - cx) * depth / fx - s * y / fx
        return self._lift(state, torch.stack((x, y, depth), -1))

    def spec(self) -> dict:
        out = {"class": "StereoCamera", **self._spec_camera()}
        out["baseline"] = float(self.baseline.detach())
        out["learn_baseline"] = self.learn_baseline
        return out
