"""The landmark sensor: a projection composed with a mount and a pose frame.

A landmark sensor measures K landmarks m_k, each through the same chain

    q   = Rᵀ (m − p)          pose frame (body pose (R, p) read from the state)
    p_s = R_sᵀ (q − t_s)       mount (the sensor's pose (R_s, t_s) in the body)
    z   = π(p_s)              projection (pinhole, stereo, lidar, range-bearing, …)

so that a new sensor is one projection π and its Jacobian J_π = ∂π/∂p_s; it then works
on every pose frame (planar (x, y, θ) or 3-D) and every mount. By the chain rule

    H_x = J_π R_sᵀ ∂q/∂pose      (then placed in the state's tangent columns)
    H_m = J_π R_sᵀ Rᵀ             (w.r.t. the landmark: the column block SLAM needs)

and where π has an inverse (``unproject``: a point p_s from a measurement, with
J_g = ∂p_s/∂z), the *mapping function* lifts a measurement to a world landmark,

    m = g(x, z) = R (R_s π⁻¹(z) + t_s) + p,
    G_x = ∂m/∂pose,   G_z = R R_s J_g.

Landmarks come either from a constant map (``landmarks``, a buffer) or from the caller
(:meth:`LandmarkSensor.measure` with per-sample points, as EKF-SLAM passes its landmark
states). Two-coordinate landmarks (planar sensors) are points (x, y, 0); their H_m and
mapping function use the first two coordinates.

Subclasses implement :meth:`LandmarkSensor.project_jacobian` (and optionally
:meth:`LandmarkSensor.unproject`, :meth:`LandmarkSensor.point_valid`,
:meth:`LandmarkSensor.point_visible`, :meth:`LandmarkSensor.point_range`) and call
:meth:`LandmarkSensor._setup` in their constructor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from torchekf.frames import Mount, PoseFrame, pose_frame
from torchekf.inductor_hints import computed_once
from torchekf.manifolds import Manifold
from torchekf.models.base import ObservationModel, check_landmarks
from torchekf.parameters import Calibration
from torchekf.small_linalg import matmul as mm

__all__ = ["LandmarkSensor", "check_range_limits"]


def check_range_limits(min_range, max_range) -> tuple[float, float | None]:
    """Validate 0 ≤ min_range < max_range (max_range None = unlimited), meters."""
    if not (math.isfinite(float(min_range)) and float(min_range) >= 0):
        raise ValueError(f"min_range must be a finite number >= 0 (meters), got {min_range!r}")
    if max_range is not None and not (
        math.isfinite(float(max_range)) and float(max_range) > float(min_range)
    ):
        raise ValueError(
            f"max_range must be > min_range ({min_range!r}) and finite, or None, got {max_range!r}"
        )
    return float(min_range), None if max_range is None else float(max_range)


class LandmarkSensor(ObservationModel, register=False):
    """K landmarks measured through a pose frame, a mount and a projection (module
    docstring).

    Attributes:
        frame: the :class:`~torchekf.frames.PoseFrame` of ``state_space``.
        mount: the sensor's :class:`~torchekf.frames.Mount`.
        landmark_dim: coordinates per landmark (2 for planar sensors, else 3).
        landmarks: the map ``(K, landmark_dim)``, or None (landmarks come from the caller).
        min_range, max_range: the sensor returns points at ranges in [min, max]
            (:meth:`point_range`; None = unlimited).
        default_state_space: the state when none is given (None: ``SE3Space()``).
    """

    frame: PoseFrame
    mount: Mount
    default_state_space: Manifold | None = None
    landmark_dim: int = 3
    min_range: float = 0.0
    max_range: float | None = None

    def _setup(
        self,
        landmarks,
        mount: Mount,
        state_space: Manifold | Mapping | None,
        *,
        widths: tuple[int, ...] = (3,),
        num_landmarks: int | None = None,
        min_range: float = 0.0,
        max_range: float | None = None,
    ) -> None:
        """Set the map (or its size), the mount, the pose frame and the range limits.

        Args:
            landmarks: the map ``(K, w)`` with w in ``widths``, or None for no map (then
                ``num_landmarks`` K is required).
            mount: the sensor's mount.
            state_space: the state (its pose frame is chosen from it); None for
                ``default_state_space``.
            widths: allowed coordinates per landmark; without a map the first.
            num_landmarks: K when there is no map.
            min_range, max_range: see the class attributes.
        """
        if landmarks is None:
            if num_landmarks is None or int(num_landmarks) < 1:
                raise ValueError(
                    f"without landmarks (no map), num_landmarks must be >= 1, got {num_landmarks!r}"
                )
            self.register_buffer("landmarks", None)
            self.num_landmarks = int(num_landmarks)
            self.landmark_dim = widths[0]
        else:
            lm = check_landmarks(landmarks, widths)
            if num_landmarks is not None and int(num_landmarks) != lm.shape[0]:
                raise ValueError(
                    f"num_landmarks={num_landmarks!r} but landmarks has {lm.shape[0]} rows"
                )
            self.register_buffer("landmarks", lm)
            self.num_landmarks = lm.shape[0]
            self.landmark_dim = lm.shape[1]
        self.mount = mount
        self.frame = pose_frame(self.default_state_space if state_space is None else state_space)
        self.state_space = self.frame.state_space
        self.min_range, self.max_range = check_range_limits(min_range, max_range)

    @property
    def extrinsic(self) -> Tensor:
        """M ``(4, 4)`` with p_sensor = M p_body (the mount's current value)."""
        return self.mount.matrix()

    # --- the projection: subclasses -------------------------------------------------

    def project_jacobian(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """z = π(p_s) and J_π = ∂z/∂p_s.

        Args:
            points: sensor-frame points p_s ``(*S, 3)``.

        Returns:
            ``(z (*S, m), J_π (*S, m, 3))``; finite everywhere (placeholders where
            :meth:`point_valid` is false).
        """
        raise NotImplementedError

    def project(self, points: Tensor) -> Tensor:
        """z = π(p_s), ``(*S, m)``. Args: points ``(*S, 3)``."""
        return self.project_jacobian(points)[0]

    def unproject(self, measurement: Tensor) -> tuple[Tensor, Tensor]:
        """π⁻¹: the sensor-frame point of a measurement and J_g = ∂p_s/∂z.

        Args:
            measurement: z ``(*S, m)``.

        Returns:
            ``(p_s (*S, 3), J_g (*S, 3, m))``.
        """
        raise NotImplementedError(f"{type(self).__name__} has no inverse (mapping function)")

    @property
    def has_inverse(self) -> bool:
        """Whether :meth:`unproject` (hence :meth:`lift`) is implemented."""
        return type(self).unproject is not LandmarkSensor.unproject

    def point_valid(self, points: Tensor) -> Tensor:
        """Where the prediction may be used (e.g. in front of the camera), bool ``(*S)``."""
        return torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)

    def point_range(self, points: Tensor) -> Tensor:
        """The range the sensor's limits apply to, ‖p_s‖ by default, ``(*S)``."""
        return torch.linalg.vector_norm(points, dim=-1)

    def point_visible(self, points: Tensor, measurement: Tensor) -> Tensor:
        """Where the real sensor returns a measurement: valid and within the range limits.

        Args:
            points: p_s ``(*S, 3)``. measurement: π(p_s) ``(*S, m)``.

        Returns:
            bool ``(*S)``.
        """
        out = self.point_valid(points)
        if self.min_range > 0 or self.max_range is not None:
            r = self.point_range(points)
            out = out & (r >= self.min_range)
            if self.max_range is not None:
                out = out & (r <= self.max_range)
        return out

    # --- the chain ------------------------------------------------------------------

    def _points(self, landmarks: Tensor | None, index: Tensor | None) -> Tensor:
        """World points ``(K, 3)`` or ``(B, K', 3)`` from a map or given landmarks."""
        if landmarks is None:
            if self.landmarks is None:
                raise ValueError(
                    f"{type(self).__name__} has no map (landmarks=None): pass the landmarks"
                )
            landmarks = self.landmarks
        if landmarks.shape[-1] != self.landmark_dim:
            raise ValueError(
                f"landmarks must have {self.landmark_dim} coordinates, got shape "
                f"{tuple(landmarks.shape)}"
            )
        if index is not None:
            landmarks = landmarks[index]
        if self.landmark_dim == 2:
            landmarks = torch.cat((landmarks, torch.zeros_like(landmarks[..., :1])), -1)
        return landmarks

    def sensor_points(
        self, state: Tensor, landmarks: Tensor, terms: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """World points in the sensor frame and the chain's Jacobian factors.

        Args:
            state: ``(*B, n)``.
            landmarks: world points ``(K, 3)`` or ``(*B, K, 3)``.
            terms: the frame's ``shared_terms`` of ``state``; None: computed here.

        Returns:
            ``(p_s (*B, K, 3), ∂q/∂pose (*B, K, 3, e), ∂p_s/∂q (3, 3))``.
        """
        q, dq = self.frame.to_body(state, landmarks, terms)
        p_s, to_sensor = self.mount.to_sensor(q)
        return p_s, dq, to_sensor

    def measure(
        self,
        state: Tensor,
        landmarks: Tensor | None = None,
        index: Tensor | None = None,
        *,
        landmark_jacobian: bool = True,
        terms: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """Predicted measurements, their Jacobians w.r.t. state and landmark, validity.

        Args:
            state: ``(*B, n)``.
            landmarks: ``(K, w)`` or per sample ``(*B, K, w)``; None = the map.
            index: optional block indices ``(B, K')`` into the landmarks.
            landmark_jacobian: also compute H_m (None otherwise).
            terms: the frame's ``shared_terms`` of ``state`` ``(*B, t)``; None: computed
                here.

        Returns:
            ``(z (*B, K, m), H_x (*B, K, m, d), H_m (*B, K, m, w), valid (*B, K))``.
        """
        points = self._points(landmarks, index)
        p_s, dq, to_sensor = self.sensor_points(state, points, terms)
        z, j_proj = self.project_jacobian(p_s)
        chain = mm(j_proj, to_sensor)
        h_x = self.frame.embed(mm(chain, dq), state)
        h_m = None
        if landmark_jacobian:
            rot, _ = self.frame.pose(state)
            h_m = (chain @ rot[..., None, :, :].mT)[..., : self.landmark_dim]
        return z, h_x, h_m, self.point_valid(p_s)

    def lift(self, state: Tensor, measurement: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The mapping function m = g(x, z) and its Jacobians (module docstring).

        Args:
            state: ``(*B, n)``.
            measurement: z ``(*B, K, m)``.

        Returns:
            ``(m (*B, K, w), G_x (*B, K, w, d), G_z (*B, K, w, m))``.
        """
        p_s, j_g = self.unproject(measurement)
        q, to_body = self.mount.to_body(p_s)
        m, dm = self.frame.to_world(state, q)
        rot, _ = self.frame.pose(state)
        g_z = rot[..., None, :, :] @ (to_body @ j_g)
        w = self.landmark_dim
        g_x = self.frame.embed(dm, state)
        return m[..., :w], g_x[..., :w, :], g_z[..., :w, :]

    # --- the ObservationModel interface ---------------------------------------------

    def forward(self, state: Tensor) -> Tensor:
        """z ``(*B, K, m)`` of the map. Args: state ``(*B, n)``."""
        p_s, _, _ = self.sensor_points(state, self._points(None, None))
        return self.project(p_s)

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, K, m), H (*B, K, m, d))`` of the map (K' blocks with ``index``)."""
        z, h_x, _, _ = self.measure(state, None, index, landmark_jacobian=False)
        return z, h_x

    def predict(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """``(z, H, valid)`` of the map in one pass (see :meth:`ObservationModel.predict`)."""
        z, h_x, _, valid = self.measure(state, None, index, landmark_jacobian=False)
        return z, h_x, valid

    def predict_rows(
        self, state: Tensor, sample: Tensor, index: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`predict` at rows of ``state`` (see :meth:`ObservationModel.predict_rows`):
        without gradients recorded, the frame's shared terms (planar: cos θ, sin θ) once
        per sample, not per row.

        With gradients recorded each row computes its own, as :meth:`predict` does: the
        gradient of a shared term sums its rows' gradients before the chain rule goes on,
        the same sum in another order, and in float32 the default scenario's L-BFGS path
        followed those last bits to a trial point whose update diverged (the fit stopped
        at epoch 1); with the per-row terms it learns float64's values.

        Args: state ``(B, n)``, sample long ``(N,)``, index long ``(N, K')``.
        Returns: ``(z (N, K', m), H (N, K', m, d), valid (N, K'))``.
        """
        if type(self).predict is not LandmarkSensor.predict:
            # A subclass's own predict is what the rows must evaluate.
            return super().predict_rows(state, sample, index)
        terms = None if torch.is_grad_enabled() else self.frame.shared_terms(state)
        if terms is not None:
            # Stored once per sample under torch.compile, not recomputed in every row.
            terms = computed_once(terms).index_select(0, sample)
        rows = state.index_select(0, sample)
        z, h_x, _, valid = self.measure(rows, None, index, landmark_jacobian=False, terms=terms)
        return z, h_x, valid

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Where the map's predictions may be used, bool ``(*B, K)`` (or ``(B, K')``)."""
        p_s, _, _ = self.sensor_points(state, self._points(None, index))
        return self.point_valid(p_s)

    def visible(self, state: Tensor) -> Tensor:
        """Where the sensor returns the map's landmarks at the true ``state``, ``(*B, K)``."""
        p_s, _, _ = self.sensor_points(state, self._points(None, None))
        return self.point_visible(p_s, self.project(p_s))

    def inverse(self, state: Tensor, measurement: Tensor) -> Tensor:
        """The mapping function: world landmarks ``(*B, K, w)`` from z ``(*B, K, m)``."""
        return self.lift(state, measurement)[0]

    def export_tensors(self) -> dict[str, Tensor]:
        """``extrinsic``: M ``(4, 4)`` (p_sensor = M p_body)."""
        return {"extrinsic": self.extrinsic}

    def mount_calibration(self) -> list[Calibration]:
        """The mount's values, named after the ``extrinsic`` argument."""
        return self.mount.calibration("extrinsic")

    def spec_overrides(self) -> dict[str, Any]:
        out = super().spec_overrides()
        if "extrinsic" in self.init_args:
            out["extrinsic"] = self.extrinsic.detach().cpu().tolist()
        return out
