"""IMU observation model: gyroscope and accelerometer.

State: a :class:`~torchekf.lie_spaces.ProductSpace` with a rotation ``R``
(:class:`~torchekf.lie_spaces.SO3Space`, body → world, z-up world), the body angular rate
``omega`` and the biases ``b_g``, ``b_a`` (ℝ³ each), and optionally a WORLD-frame linear
acceleration ``a`` and a body angular acceleration ``alpha``. The default space is the
quadrotor state of :mod:`torchekf.models.quadrotor` plus the biases,

    (p, R, v, omega, b_g, b_a)  — 24 entries, tangent 18.

Extrinsics: the IMU orientation ``_B R_I`` (IMU → body coordinates) and
position ``r = _B p_I`` (lever arm) in the body frame. Measurement (K = 1, m = 6, gyro
first), in IMU coordinates:

    z_ω = _B R_Iᵀ ω + b_g
    z_a = _B R_Iᵀ ( Rᵀ(a + g e₃) + α × r + ω × (ω × r) ) + b_a

The accelerometer measures specific force (acceleration minus gravity), so a level IMU
at rest (R = I, a = 0) reads z_a = (0, 0, +g): a body-frame "a − g Rᵀ e₃" would have the
gravity sign flipped. The lever-arm terms α × r + ω × (ω × r) are α̂ r + ω̂² r.

Simplification: a state component ``a`` / ``alpha`` is used when the space has one;
without it that term is ZERO (the quasi-static approximation: for the default quadrotor
state the accelerometer sees only gravity, the centripetal lever-arm term and the bias).

Jacobian (analytic, right perturbation R ⊕ δφ = R exp(δφ^), additive elsewhere; equals
the generic autodiff path), with s = Rᵀ(a + g e₃), Q = _B R_Iᵀ:

    ∂z_ω/∂δω = Q,   ∂z_ω/∂b_g = I,   ∂z_a/∂δφ = Q s^,   ∂z_a/∂a = Q Rᵀ,
    ∂z_a/∂α = −Q r^,   ∂z_a/∂ω = Q((ω·r) I + ω rᵀ − 2 r ωᵀ),   ∂z_a/∂b_a = I.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from torchekf.frames import Mount, rotation_matrix
from torchekf.lie import so3
from torchekf.lie_spaces import ProductSpace, SO3Space, space_from_spec
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.base import ObservationModel, gather_blocks
from torchekf.parameters import Calibration, labels_for, vector3

__all__ = ["IMU", "imu_state_space"]


def imu_state_space() -> ProductSpace:
    """``(p, R, v, omega, b_g, b_a)``: the quadrotor state plus gyro and accel biases."""
    v3 = VectorSpace(3)
    return ProductSpace(
        [("p", v3), ("R", SO3Space()), ("v", v3), ("omega", v3), ("b_g", v3), ("b_a", v3)]
    )


class IMU(ObservationModel):
    """Gyroscope + accelerometer on a product state (module docstring).

    Args:
        state_space: a ProductSpace (or its spec) with the named components; default
            :func:`imu_state_space`.
        rotation: name of the SO3Space component R (body → world).
        omega: name of the body angular rate component.
        gyro_bias, accel_bias: names of the bias components.
        accel: name of a world-frame acceleration component; None: ``"a"`` if the space
            has it, else the term is zero.
        angular_accel: name of a body angular-acceleration component; None: ``"alpha"``
            if the space has it, else zero.
        imu_rotation: ``_B R_I`` (IMU → body), default I (strapdown).
        lever_arm: ``r = _B p_I`` in the body frame (m), default 0.
        gravity: g (m/s²), default 9.81.
        learn_lever_arm: make r an ``nn.Parameter``.
    """

    def __init__(
        self,
        state_space: Manifold | Mapping | None = None,
        rotation: str = "R",
        omega: str = "omega",
        gyro_bias: str = "b_g",
        accel_bias: str = "b_a",
        accel: str | None = None,
        angular_accel: str | None = None,
        imu_rotation=None,
        lever_arm=(0.0, 0.0, 0.0),
        gravity: float = 9.81,
        learn_lever_arm: bool = False,
    ) -> None:
        super().__init__()
        if state_space is None:
            state_space = imu_state_space()
        if isinstance(state_space, Mapping):
            state_space = space_from_spec(state_space)
        if not isinstance(state_space, ProductSpace):
            raise ValueError(f"state_space must be a ProductSpace, got {state_space!r}")
        self.state_space = state_space
        self.measurement_space = VectorSpace(6)
        self.measurement_names = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
        self.num_landmarks = 1
        names = state_space.names
        accel = accel if accel is not None else ("a" if "a" in names else None)
        if angular_accel is None:
            angular_accel = "alpha" if "alpha" in names else None
        self.names = {
            "rotation": rotation,
            "omega": omega,
            "gyro_bias": gyro_bias,
            "accel_bias": accel_bias,
            "accel": accel,
            "angular_accel": angular_accel,
        }
        for role, name in self.names.items():
            if name is None:
                continue
            if name not in names:
                raise ValueError(f"state_space has no component {name!r} ({role}); has {names}")
            want = SO3Space() if role == "rotation" else VectorSpace(3)
            if state_space[name] != want:
                raise ValueError(f"component {name!r} ({role}) must be {want!r}")
        self.gravity = float(gravity)
        if not self.gravity > 0:
            raise ValueError(f"gravity must be positive, got {gravity!r}")
        rotation_bi = (
            None if imu_rotation is None else rotation_matrix(imu_rotation, "imu_rotation")
        )
        self.mount = Mount(
            rotation=rotation_bi,
            translation=vector3(lever_arm, "lever_arm"),
            learn_translation=learn_lever_arm,
        )

    @property
    def imu_rotation(self) -> Tensor:
        """_B R_I ``(3, 3)``, IMU → body coordinates."""
        return self.mount.rotation()

    @property
    def lever_arm(self) -> Tensor:
        """r = _B p_I ``(3,)`` (the parameter itself when learnable)."""
        return self.mount.translation

    def _get(self, state: Tensor, role: str) -> Tensor | None:
        name = self.names[role]
        if name is None:
            return None
        return state[..., self.state_space.ambient_slice(name)]

    def _check_state(self, state: Tensor) -> None:
        dim = self.state_space.dim
        if not isinstance(state, Tensor) or state.shape[-1:] != (dim,):
            shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
            raise ValueError(f"state must have shape (*B, {dim}), got {shape}")

    def _terms(self, state: Tensor):
        self._check_state(state)
        R = SO3Space.to_matrix(self._get(state, "rotation"))
        w = self._get(state, "omega")
        a = self._get(state, "accel")
        alpha = self._get(state, "angular_accel")
        up = state.new_zeros(3)
        up = torch.cat((up[:2], up.new_full((1,), self.gravity)))
        s_world = up if a is None else a + up
        s = (R.mT @ s_world[..., None])[..., 0]
        r = self.lever_arm.to(state.dtype)
        return R, w, alpha, s, r

    def forward(self, state: Tensor) -> Tensor:
        """z = (z_ω, z_a). Args: state ``(*B, n)``. Returns ``(*B, 1, 6)``."""
        R, w, alpha, s, r = self._terms(state)
        Q = self.imu_rotation.to(state.dtype).mT
        r = r.expand_as(w)
        f = s + torch.linalg.cross(w, torch.linalg.cross(w, r))
        if alpha is not None:
            f = f + torch.linalg.cross(alpha, r)
        gyro = (Q @ w[..., None])[..., 0] + self._get(state, "gyro_bias")
        acc = (Q @ f[..., None])[..., 0] + self._get(state, "accel_bias")
        return torch.cat((gyro, acc), -1)[..., None, :]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(z (*B, 1, 6), H (*B, 1, 6, d))``, analytic (module docstring)."""
        z = self.forward(state)
        R, w, alpha, s, r = self._terms(state)
        batch = state.shape[:-1]
        Q = self.imu_rotation.to(state.dtype).mT
        eye = torch.eye(3, dtype=state.dtype, device=state.device)
        H = state.new_zeros(*batch, 6, self.state_space.tangent_dim)

        def cols(role: str) -> slice:
            return self.state_space.tangent_slice(self.names[role])

        H[..., :3, cols("omega")] = Q.expand(*batch, 3, 3)
        H[..., :3, cols("gyro_bias")] = eye.expand(*batch, 3, 3)
        H[..., 3:, cols("accel_bias")] = eye.expand(*batch, 3, 3)
        H[..., 3:, cols("rotation")] = Q @ so3.hat(s)
        wr = (w * r).sum(-1)[..., None, None]
        dcent = wr * eye + w[..., :, None] * r[:, None].mT - 2.0 * r[:, None] * w[..., None, :]
        H[..., 3:, cols("omega")] = Q @ dcent
        if self.names["accel"] is not None:
            H[..., 3:, cols("accel")] = Q @ R.mT
        if self.names["angular_accel"] is not None:
            H[..., 3:, cols("angular_accel")] = (-(Q @ so3.hat(r))).expand(*batch, 3, 3)
        H = H[..., None, :, :]
        if index is None:
            return z, H
        return gather_blocks(z, index), gather_blocks(H, index)

    def spec_overrides(self) -> dict:
        # The component names as resolved against the state space (None picks defaults).
        return {**super().spec_overrides(), **self.names}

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
