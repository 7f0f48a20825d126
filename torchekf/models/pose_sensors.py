"""Position sensors: an antenna's position (GPS) and landmark positions in the sensor frame.

* :class:`PositionSensor` (GPS / absolute position, K = 1): the antenna sits at the
  lever arm ℓ in the body frame, z = p + R ℓ — the pose frame's ``to_world`` of ℓ
  (:mod:`torchekf.frames`), so on a 3-D pose H = [R, −R ℓ^] w.r.t. ξ = (v, ω).
* :class:`LandmarkPositionSensor` (e.g. an RGB-D camera or a 3-D lidar that identifies
  K landmarks): z_k = p_s = R_sᵀ(Rᵀ(m_k − p) − t_s), the landmark in the sensor frame;
  the projection is the identity (J = I) and so is its inverse.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from torchekf.frames import Mount, pose_frame
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.base import ObservationModel, gather_blocks
from torchekf.models.landmark import LandmarkSensor
from torchekf.parameters import Calibration, labels_for, vector3

__all__ = ["PositionSensor", "LandmarkPositionSensor"]


class PositionSensor(ObservationModel):
    """Absolute position of an antenna (GPS) on the body: z = p + R ℓ (K = 1, m = 3).

    Args:
        lever_arm: ℓ, the antenna position in the body frame in meters (default 0).
        learn_lever_arm: learn ℓ (calibration by training).
        state_space: the body state: ``SE3Space()`` by default, any 3-D pose state, or a
            planar (x, y, θ) state.
    """

    def __init__(
        self,
        lever_arm=(0.0, 0.0, 0.0),
        learn_lever_arm: bool = False,
        state_space: Manifold | Mapping | None = None,
    ) -> None:
        super().__init__()
        self.mount = Mount(
            translation=vector3(lever_arm, "lever_arm"), learn_translation=learn_lever_arm
        )
        self.frame = pose_frame(state_space)
        self.state_space = self.frame.state_space
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("x", "y", "z")
        self.num_landmarks = 1

    @property
    def lever_arm(self) -> Tensor:
        """ℓ ``(3,)`` (the parameter itself when learnable)."""
        return self.mount.translation

    def forward(self, state: Tensor) -> Tensor:
        """z ``(*B, 1, 3)`` (world frame). Args: state ``(*B, n)``."""
        return self.frame.to_world(state, self.lever_arm[None])[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, 1, 3), H (*B, 1, 3, d))`` (K' blocks with ``index``)."""
        z, jac = self.frame.to_world(state, self.lever_arm[None])
        jac = self.frame.embed(jac, state)
        if index is None:
            return z, jac
        return gather_blocks(z, index), gather_blocks(jac, index)

    def calibration(self) -> list[Calibration]:
        return [
            Calibration(
                "lever_arm",
                self.lever_arm,
                "m",
                self.mount.learn_translation,
                labels_for(3),
                relative_error=False,
                arg="lever_arm",
            )
        ]


class LandmarkPositionSensor(LandmarkSensor):
    """Positions of K landmarks in the sensor frame: z_k = R_sᵀ(Rᵀ(m_k − p) − t_s).

    With the default extrinsic M = I this is z_k = Rᵀ(m_k − p) (body frame).

    Args:
        landmarks: the map ``(K, 3)``; None without a map (give ``num_landmarks``).
        extrinsic: M ``(4, 4)`` with p_sensor = M p_body (default identity).
        max_range: the sensor returns landmarks closer than this (meters); None: all.
        learn_extrinsic: learn the sensor's position and a rotation correction.
        state_space: the body state: ``SE3Space()`` by default, any 3-D pose state, or a
            planar (x, y, θ) state.
        num_landmarks: K without a map.
    """

    def __init__(
        self,
        landmarks,
        extrinsic=None,
        max_range: float | None = None,
        learn_extrinsic: bool = False,
        state_space: Manifold | Mapping | None = None,
        num_landmarks: int | None = None,
    ) -> None:
        super().__init__()
        mount = Mount(extrinsic, learn_translation=learn_extrinsic, learn_rotation=learn_extrinsic)
        self._setup(landmarks, mount, state_space, num_landmarks=num_landmarks, max_range=max_range)
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("x", "y", "z")

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        eye = torch.eye(3, dtype=points.dtype, device=points.device)
        return points, eye.expand(*points.shape, 3)

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        eye = torch.eye(3, dtype=measurement.dtype, device=measurement.device)
        return measurement, eye.expand(*measurement.shape, 3)

    def calibration(self) -> list[Calibration]:
        return self.mount_calibration()
