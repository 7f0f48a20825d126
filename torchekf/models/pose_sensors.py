"""Position sensors on a 3-D pose T = (R, p) ∈ SE(3) (lecture "Common Observation Models").

State: the body pose T (world ← body) in one of two layouts:

* an :class:`~torchekf.lie_spaces.SE3Space`, or the FIRST component of a
  :class:`~torchekf.lie_spaces.ProductSpace`: the pose is read from the first 12 entries
  ``[R | p]`` row-major, with the RIGHT perturbation of SE(3),

      T ⊕ ξ = T exp(ξ^):   R ← R exp(ω^) ≈ R (I + ω^),   p ← p + R J_l(ω) v ≈ p + R v;

* a ``ProductSpace`` with components ``p`` (ℝ³, world frame) and ``R``
  (:class:`~torchekf.lie_spaces.SO3Space`) anywhere in it (the quadrotor / IMU states),
  perturbed as p ← p + δp, R ← R exp(δφ^).

The models below derive their Jacobians w.r.t. the SE(3) tangent ξ = (v, ω);
:meth:`PoseObservationModel.embed` maps them into the state's tangent. To first order
δp = R v and δφ = ω, so ∂z/∂δp = (∂z/∂v) Rᵀ and ∂z/∂δφ = ∂z/∂ω; the columns of any
further components are zero.

* :class:`PositionSensor` (GPS / absolute position, K = 1) with the antenna at the lever
  arm ℓ in the body frame:  z = p + R ℓ.
  First order: p + R v + R (I + ω^) ℓ = z + R v − R ℓ^ ω, so  H = [R, −R ℓ^].
* :class:`LandmarkPositionSensor` (the lecture's "position sensor": K known landmarks in
  the body frame, e.g. an RGB-D camera or a 3-D lidar that identifies them):
  q_k = Rᵀ(m_k − p).  First order:  exp(−ω^) Rᵀ(m − p − R v) ≈ (I − ω^)(q − v)
  = q − v + q^ ω, so  ∂q/∂v = −I,  ∂q/∂ω = q^  (H = [−I, q^]). With a sensor extrinsic
  M (p_sensor = M p_body) the measurement is z = M_R q + M_t and H = M_R [−I, q^].

:class:`PoseObservationModel` holds the shared pose handling and is the base of the
camera models in :mod:`torchekf.models.stereo` and :mod:`torchekf.models.distortion`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from torchekf.extrinsics import check_transform
from torchekf.lie import se3, so3
from torchekf.lie_spaces import ProductSpace, SE3Space, SO3Space, space_from_spec
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.base import ObservationModel, check_landmarks, gather_blocks
from torchekf.parameters import register_value, vector3

__all__ = [
    "PoseObservationModel",
    "PositionSensor",
    "LandmarkPositionSensor",
    "pose_state_space",
]

POSE_DIM = 12
POSE_TANGENT_DIM = 6


def _has_position_rotation(space: ProductSpace) -> bool:
    names = space.names
    return (
        "p" in names
        and "R" in names
        and space["p"] == VectorSpace(3)
        and isinstance(space["R"], SO3Space)
    )


def pose_state_space(state_space: Manifold | Mapping | None) -> Manifold:
    """Validate a state space that holds a 3-D pose (the two layouts of the module docstring).

    Args:
        state_space: None (→ ``SE3Space()``), an ``SE3Space``, a ``ProductSpace`` whose
            first component is an ``SE3Space``, a ``ProductSpace`` with components ``p``
            (ℝ³) and ``R`` (SO3Space), or the ``spec()`` of one of those.

    Returns:
        The space.
    """
    if state_space is None:
        return SE3Space()
    if isinstance(state_space, Mapping):
        state_space = space_from_spec(state_space)
    if isinstance(state_space, SE3Space):
        return state_space
    if isinstance(state_space, ProductSpace) and (
        isinstance(state_space.components[0][1], SE3Space) or _has_position_rotation(state_space)
    ):
        return state_space
    raise ValueError(
        "state_space must be SE3Space(), a ProductSpace whose first component is "
        "SE3Space() (the pose), or a ProductSpace with components 'p' (VectorSpace(3)) "
        f"and 'R' (SO3Space()), got {state_space!r}"
    )


class PoseObservationModel(ObservationModel):
    """Shared handling of an SE(3) pose state (see the module docstring).

    Subclasses call :meth:`_set_state_space` in ``__init__``.
    """

    def _set_state_space(self, state_space) -> None:
        self.state_space = pose_state_space(state_space)
        space = self.state_space
        # p/R layout: None for the SE(3)-first layout, else the two components' slices.
        self._pr_slices = None
        if isinstance(space, ProductSpace) and not isinstance(space.components[0][1], SE3Space):
            self._pr_slices = (space.slices("p"), space.slices("R"))

    def pose(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """R ``(*B, 3, 3)`` and p ``(*B, 3)`` of ``state`` ``(*B, n)``."""
        dim = self.state_space.dim
        if not isinstance(state, Tensor) or state.shape[-1:] != (dim,):
            shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
            layout = "[R | p] row-major first" if self._pr_slices is None else "components p, R"
            raise ValueError(f"state must have shape (*B, {dim}) (the pose {layout}), got {shape}")
        if self._pr_slices is not None:
            (p_amb, _), (r_amb, _) = self._pr_slices
            return state[..., r_amb].reshape(*state.shape[:-1], 3, 3), state[..., p_amb]
        top = state[..., :POSE_DIM].reshape(*state.shape[:-1], 3, 4)
        return top[..., :3], top[..., 3]

    def embed(self, jac: Tensor, rot: Tensor) -> Tensor:
        """Map a Jacobian w.r.t. ξ = (v, ω), ``(*B, ..., 6)``, into the state's tangent.

        Args:
            jac: ``(*B, *E, 6)``.
            rot: R ``(*B, 3, 3)`` of the state (used by the p/R layout only).

        Returns:
            ``(*B, *E, d)``: zero columns for the components that are not the pose.
        """
        d = self.state_space.tangent_dim
        if self._pr_slices is None:
            if d == POSE_TANGENT_DIM:
                return jac
            return torch.cat((jac, jac.new_zeros(*jac.shape[:-1], d - POSE_TANGENT_DIM)), -1)
        (_, p_tan), (_, r_tan) = self._pr_slices
        rot = rot.reshape(rot.shape[:-2] + (1,) * (jac.ndim - rot.ndim) + rot.shape[-2:])
        out = jac.new_zeros(*jac.shape[:-1], d)
        out[..., p_tan] = jac[..., :3] @ rot.mT
        out[..., r_tan] = jac[..., 3:]
        return out

    def body_points(self, state: Tensor, points: Tensor) -> Tensor:
        """q = Rᵀ(m − p). Args: points ``(K, 3)`` or ``(*B, K, 3)``. Returns ``(*B, K, 3)``."""
        rot, pos = self.pose(state)
        diff = points - pos[..., None, :]
        return torch.einsum("...ji,...kj->...ki", rot, diff)

    def sensor_points(
        self, state: Tensor, points: Tensor, extrinsic: Tensor
    ) -> tuple[Tensor, Tensor]:
        """World points in a sensor frame and their Jacobian w.r.t. the pose tangent.

        p_s = M_R Rᵀ(m − p) + M_t and ∂p_s/∂ξ = M_R [−I, q^] with q = Rᵀ(m − p).

        Args:
            state: ``(*B, n)``.
            points: world points ``(K, 3)`` or ``(*B, K, 3)``.
            extrinsic: M ``(4, 4)`` (p_sensor = M p_body).

        Returns:
            ``(p_s (*B, K, 3), ∂p_s/∂ξ (*B, K, 3, 6))``.
        """
        q = self.body_points(state, points)
        rot, trans = extrinsic[:3, :3], extrinsic[:3, 3]
        p_s = q @ rot.T + trans
        d_rot = torch.einsum("ij,...jk->...ik", rot, so3.hat(q))
        jac = torch.cat((-rot.expand_as(d_rot), d_rot), -1)
        return p_s, jac

    def _spec_state_space(self) -> dict:
        return self.state_space.spec()


class PositionSensor(PoseObservationModel):
    """Absolute position of an antenna (GPS) on the body: z = p + R ℓ (K = 1, m = 3).

    ``H = [R, −R ℓ^]`` w.r.t. ξ = (v, ω) (see the module docstring).

    Args:
        lever_arm: ℓ, the antenna position in the body frame in meters (default 0).
        learn_lever_arm: make ℓ an ``nn.Parameter`` (calibration by training).
        state_space: ``SE3Space()`` (default), a ``ProductSpace`` with the pose first or
            with components ``p`` (ℝ³) and ``R`` (SO3Space), or the spec of one
            (:func:`~torchekf.models.pose_sensors.pose_state_space`).
    """

    def __init__(
        self,
        lever_arm=(0.0, 0.0, 0.0),
        learn_lever_arm: bool = False,
        state_space: Manifold | Mapping | None = None,
    ) -> None:
        super().__init__()
        self.learn_lever_arm = bool(learn_lever_arm)
        register_value(self, "lever_arm", vector3(lever_arm, "lever_arm"), self.learn_lever_arm)
        self._set_state_space(state_space)
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("x", "y", "z")
        self.num_landmarks = 1

    def forward(self, state: Tensor) -> Tensor:
        """z ``(*B, 1, 3)`` (world frame). Args: state ``(*B, n)``."""
        rot, pos = self.pose(state)
        return (pos + (rot @ self.lever_arm[:, None])[..., 0])[..., None, :]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, 1, 3), H = [R, −R ℓ^] (*B, 1, 3, d))`` (K' blocks with ``index``)."""
        rot, _ = self.pose(state)
        z = self(state)
        jac = torch.cat((rot, -rot @ so3.hat(self.lever_arm)), -1)
        jac = self.embed(jac, rot)[..., None, :, :]
        if index is None:
            return z, jac
        return gather_blocks(z, index), gather_blocks(jac, index)

    def spec(self) -> dict:
        return {
            "class": "PositionSensor",
            "lever_arm": self.lever_arm.detach().tolist(),
            "learn_lever_arm": self.learn_lever_arm,
            "state_space": self._spec_state_space(),
        }


class LandmarkPositionSensor(PoseObservationModel):
    """Positions of K known landmarks in the sensor frame: z_k = M_R Rᵀ(m_k − p) + M_t.

    With the default extrinsic M = I this is the lecture's position sensor
    z_k = Rᵀ(m_k − p) (body frame); ``H = M_R [−I, q^]``, q = Rᵀ(m − p).

    Args:
        landmarks: world points m_k, ``(K, 3)``.
        extrinsic: M ``(4, 4)`` with p_sensor = M p_body (default identity).
        max_range: the sensor returns landmarks closer than this (meters); None: all.
        state_space: ``SE3Space()`` (default), a ``ProductSpace`` with the pose first or
            with components ``p`` (ℝ³) and ``R`` (SO3Space), or the spec of one
            (:func:`~torchekf.models.pose_sensors.pose_state_space`).
    """

    def __init__(
        self,
        landmarks,
        extrinsic=None,
        max_range: float | None = None,
        state_space: Manifold | Mapping | None = None,
    ) -> None:
        super().__init__()
        lm = check_landmarks(landmarks)
        if extrinsic is None:
            extrinsic = torch.eye(4, dtype=lm.dtype)
        if max_range is not None and not (math.isfinite(float(max_range)) and float(max_range) > 0):
            raise ValueError(
                f"max_range must be a finite number > 0 (meters) or None, got {max_range!r}"
            )
        self.register_buffer("landmarks", lm)
        self.register_buffer("extrinsic", check_transform(extrinsic, "extrinsic").to(lm.dtype))
        self.max_range = None if max_range is None else float(max_range)
        self._set_state_space(state_space)
        self.measurement_space = VectorSpace(3)
        self.measurement_names = ("x", "y", "z")
        self.num_landmarks = lm.shape[0]

    def _landmarks(self, index: Tensor | None) -> Tensor:
        return self.landmarks if index is None else self.landmarks[index]

    def forward(self, state: Tensor) -> Tensor:
        """z ``(*B, K, 3)``. Args: state ``(*B, n)``."""
        return self.sensor_points(state, self.landmarks, self.extrinsic)[0]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, K, 3), H (*B, K, 3, d))``; only the K' landmarks ``index`` when given."""
        z, jac = self.sensor_points(state, self._landmarks(index), self.extrinsic)
        return z, self.embed(jac, self.pose(state)[0])

    def visible(self, state: Tensor) -> Tensor:
        """Landmarks within ``max_range`` (all when it is None)."""
        z = self(state)
        if self.max_range is None:
            return torch.ones(z.shape[:-1], dtype=torch.bool, device=z.device)
        return z.norm(dim=-1) < self.max_range

    def inverse(self, state: Tensor, measurement: Tensor) -> Tensor:
        """World points from measurements: m = R M⁻¹(z) + p.

        Args:
            state: ``(*B, n)``.
            measurement: ``(*B, K, 3)``.

        Returns:
            ``(*B, K, 3)``.
        """
        rot, pos = self.pose(state)
        inv = se3.inverse(self.extrinsic)
        q = measurement @ inv[:3, :3].T + inv[:3, 3]
        return torch.einsum("...ij,...kj->...ki", rot, q) + pos[..., None, :]

    def spec(self) -> dict:
        return {
            "class": "LandmarkPositionSensor",
            "landmarks": self.landmarks.tolist(),
            "extrinsic": self.extrinsic.tolist(),
            "max_range": self.max_range,
            "state_space": self._spec_state_space(),
        }
