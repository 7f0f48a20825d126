"""Rectified stereo camera: left pixel and disparity of K landmarks.

In the left camera's optical frame (z forward, x right, y down) with the right camera
at +b along x (both share the intrinsics K of :mod:`torchekf.models.camera`), a point
p_c = (X, Y, Z) projects to

    u_L = (f_x X + s Y)/Z + c_x,   v_L = f_y Y/Z + c_y        (left pixel)
    u_R = (f_x (X − b) + s Y)/Z + c_x,   v_R = v_L              (right pixel)
    d   = u_L − u_R = f_x b / Z                               (disparity, > 0 in front)

and the measurement is z = (u_L, v_L, d) (the skew cancels in d), with

    J = ∂z/∂p_c = [[f_x/Z, s/Z, −(f_x X + s Y)/Z²], [0, f_y/Z, −f_y Y/Z²], [0, 0, −d/Z]].

Its inverse triangulates: Z = f_x b / d, then X, Y as for the depth camera. The
baseline b > 0 is learnable (as log b). Where Z ≤ the minimum depth the prediction uses
the placeholder Z = 1 (``point_valid`` is false there and the filter masks it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from torchekf.manifolds import VectorSpace
from torchekf.models.camera import (
    CameraSensor,
    PinholeIntrinsics,
    project_pinhole_depth,
    safe_depth,
    unproject_pinhole_depth,
)
from torchekf.parameters import Calibration, Positive, positive_float, register_value

__all__ = ["StereoCamera"]


class StereoCamera(CameraSensor):
    """(u_L, v_L, disparity) of K landmarks seen by a rectified stereo pair.

    ``point_visible``: within the depth range and inside the image of BOTH cameras
    (u_R = u_L − d).

    Args:
        landmarks: the map ``(K, 3)``; None without a map (give ``num_landmarks``).
        intrinsics: a :class:`PinholeIntrinsics` or a mapping ``{fx, fy, cx, cy[, skew]}``
            (shared by both rectified cameras).
        baseline: b > 0 in meters, the right camera's offset along the left camera's x.
        extrinsic: M ``(4, 4)``, body → LEFT camera (p_cam = M p_body); default identity.
        learn_baseline: learn log b.
        **camera: the other arguments of :class:`~torchekf.models.camera.CameraSensor`
            (image_size, depth_range, learn_intrinsics, learn_skew, learn_extrinsic,
            state_space — ``SE3Space()`` by default —, num_landmarks).
    """

    measurement_space = VectorSpace(3)
    measurement_names = ("u", "v", "disparity")

    def __init__(
        self,
        landmarks,
        intrinsics: PinholeIntrinsics | Mapping,
        baseline: float,
        extrinsic=None,
        learn_baseline: bool = True,
        **camera: Any,
    ) -> None:
        super().__init__(landmarks, intrinsics, extrinsic, **camera)
        b = positive_float(baseline, "baseline", "meters")
        self.learn_baseline = bool(learn_baseline)
        log_b = Positive().raw(torch.tensor(b, dtype=torch.get_default_dtype()))
        register_value(self, "log_baseline", log_b, self.learn_baseline)

    @property
    def baseline(self) -> Tensor:
        """b, a 0-d tensor (in the graph)."""
        return Positive()(self.log_baseline)

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        values = self.intrinsics.values()
        z, jac = project_pinhole_depth(points, values, self.depth_range[0])
        inv = 1.0 / safe_depth(points[..., 2], self.depth_range[0])
        d = values[0] * self.baseline * inv
        zero = torch.zeros_like(d)
        last = torch.stack((zero, zero, -d * inv), -1)
        jac = torch.cat((jac[..., :2, :], last[..., None, :]), -2)
        return torch.cat((z[..., :2], d[..., None]), -1), jac

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        """Triangulation: Z = f_x b / d (d ≤ 0, a point at or beyond infinity, is lifted
        with the placeholder d = 1 px: finite, masked by callers)."""
        values = self.intrinsics.values()
        d = measurement[..., 2]
        d = torch.where(d > 0, d, torch.ones_like(d))
        depth = values[0] * self.baseline / d
        p_c, jac = unproject_pinhole_depth(
            torch.cat((measurement[..., :2], depth[..., None]), -1), values
        )
        return p_c, torch.cat((jac[..., :2], jac[..., 2:] * (-depth / d)[..., None, None]), -1)

    def stereo_pixels(self, state: Tensor) -> Tensor:
        """The four-row model (u_L, v_L, u_R, v_R) of the map, ``(*B, K, 4)``.

        u_R and v_R are computed by projecting p_c − b e₁ (not from d), so this checks
        the disparity formula.
        """
        p_c, _, _ = self.sensor_points(state, self._points(None, None))
        values = self.intrinsics.values()
        left, _ = project_pinhole_depth(p_c, values, self.depth_range[0])
        shift = torch.zeros(3, dtype=p_c.dtype, device=p_c.device)
        shift[0] = 1.0
        right, _ = project_pinhole_depth(p_c - self.baseline * shift, values, self.depth_range[0])
        return torch.cat((left[..., :2], right[..., :2]), -1)

    def point_visible(self, points: Tensor, measurement: Tensor) -> Tensor:
        u, v, d = measurement.unbind(-1)
        return super().point_visible(points, measurement) & self.in_image(u - d, v)

    def calibration(self) -> list[Calibration]:
        return [
            *self.intrinsics.calibration(),
            Calibration("baseline", self.baseline, "m", self.learn_baseline, arg="baseline"),
            *self.mount_calibration(),
        ]
