"""Pose frames and sensor mounts: where a body pose sits in a state, and where a sensor
sits on the body.

Every sensor of the library measures something of a point (a landmark, the antenna, the
IMU) in its own frame. Two pieces take a point there:

* a **pose frame** reads the body pose (R, p) (body → world) from the state and maps
  world points into the body frame and back,

      q = Rᵀ (m − p),        m = R q + p,

  with their Jacobians with respect to the pose (in the state's tangent space) and the
  point;
* a **mount** (:class:`Mount`) holds the sensor's pose in the body, (R_s, t_s) (sensor →
  body, as a URDF joint stores it), and maps body points into the sensor frame,

      p_s = R_sᵀ (q − t_s)      — the extrinsic M = [R_sᵀ, −R_sᵀ t_s; 0, 1], p_s = M q.

Pose frames (chosen from the state space by :func:`pose_frame`):

* :class:`PlanarFrame` — (x, y, θ) on flat ground, the whole state or the first component
  of a product: R = R_z(θ), p = (x, y, 0). With c = cos θ, s = sin θ:

      ∂q/∂(x, y, θ) = [[−c, −s, q_y], [s, −c, −q_x], [0, 0, 0]],
      ∂m/∂(x, y, θ) = [[1, 0, −(s q_x + c q_y)], [0, 1, c q_x − s q_y], [0, 0, 0]].

* :class:`SE3Frame` — a 3-D pose in one of two layouts: an ``SE3Space`` (alone or first in
  a product: the 12 entries [R | p] row-major, right perturbation T ⊕ ξ = T exp(ξ^) with
  ξ = (v, ω)), or a product with components ``p`` (ℝ³, world) and ``R`` (``SO3Space``)
  anywhere (p ← p + δp, R ← R exp(δφ^)). To first order R exp(ω^) ≈ R (I + ω^) and
  p + R v, so with respect to ξ

      ∂q/∂ξ = [−I, q^],        ∂m/∂ξ = [R, −R q^],

  and in the p/R layout δp = R v, δφ = ω: ∂/∂δp = (∂/∂v) Rᵀ, ∂/∂δφ = ∂/∂ω. Columns of the
  state's other components are zero.

In both, ∂q/∂m = Rᵀ and ∂m/∂q = R.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from torchekf.extrinsics import check_transform
from torchekf.lie import so3
from torchekf.lie_spaces import ProductSpace, SE3Space, SO3Space, space_from_spec
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.parameters import Calibration, labels_for, register_value, vector3
from torchekf.small_linalg import matmul as mm

__all__ = [
    "PLANAR_POSE",
    "Mount",
    "PlanarFrame",
    "PoseFrame",
    "SE3Frame",
    "pose_frame",
    "rotation_matrix",
    "stack_matrix",
    "yaw_rotation",
]

PLANAR_POSE = VectorSpace(3, angle_indices=(2,))


def stack_matrix(rows: Sequence[Sequence[Tensor]]) -> Tensor:
    """Matrices from their entries: ``rows[i][j]`` ``(*S)`` (broadcast) → ``(*S, r, c)``."""
    flat = torch.broadcast_tensors(*(entry for row in rows for entry in row))
    cols = len(rows[0])
    return torch.stack(
        [torch.stack(flat[i * cols : (i + 1) * cols], -1) for i in range(len(rows))], -2
    )


def yaw_rotation(theta: Tensor) -> Tensor:
    """R_z(θ). Args: theta ``(*B,)``. Returns ``(*B, 3, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return stack_matrix([[c, -s, zero], [s, c, zero], [zero, zero, one]])


def _as_space(state_space: Manifold | Mapping) -> Manifold:
    return space_from_spec(state_space) if isinstance(state_space, Mapping) else state_space


def _check_state(state: Tensor, dim: int, layout: str) -> None:
    if not isinstance(state, Tensor) or state.shape[-1:] != (dim,):
        shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
        raise ValueError(f"state must have shape (*B, {dim}) ({layout}), got {shape}")


def _check_terms(terms: Tensor, state: Tensor, width: int, what: str) -> None:
    if not isinstance(terms, Tensor) or terms.shape != state.shape[:-1] + (width,):
        shape = tuple(terms.shape) if isinstance(terms, Tensor) else type(terms).__name__
        raise ValueError(
            f"terms must have shape {(*state.shape[:-1], width)} ({what} of each state), "
            f"got {shape}"
        )


class PoseFrame:
    """A body pose read from a state (module docstring). Compared by equality of spaces.

    Attributes:
        state_space: the full state space.
        pose_dim: e, the number of pose tangent coordinates the Jacobians below use
            (3 planar, 6 for SE(3)).
    """

    state_space: Manifold
    pose_dim: int

    def pose(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """R ``(*B, 3, 3)`` (body → world) and p ``(*B, 3)`` of ``state`` ``(*B, n)``."""
        raise NotImplementedError

    def shared_terms(self, state: Tensor) -> Tensor | None:
        """What :meth:`to_body` computes from the pose alone, for the K points to share:
        ``(*B, t)``, or None where there is nothing worth sharing (the default).

        A caller that evaluates many points of one state in separate rows (the filter's
        packed update: one row per measured landmark) computes these once per state and
        passes each row its state's, instead of every row computing its own.
        """
        return None

    def to_body(
        self, state: Tensor, points: Tensor, terms: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """q = Rᵀ(m − p) and ∂q/∂pose.

        Args:
            state: ``(*B, n)``.
            points: world points m, ``(K, 3)`` or ``(*B, K, 3)``.
            terms: :meth:`shared_terms` of ``state`` ``(*B, t)``; None: computed here.

        Returns:
            ``(q (*B, K, 3), ∂q/∂pose (*B, K, 3, e))``.
        """
        raise NotImplementedError

    def to_world(self, state: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """m = R q + p and ∂m/∂pose.

        Args:
            state: ``(*B, n)``.
            points: body points q, ``(K, 3)`` or ``(*B, K, 3)``.

        Returns:
            ``(m (*B, K, 3), ∂m/∂pose (*B, K, 3, e))``.
        """
        raise NotImplementedError

    def embed(self, jac: Tensor, state: Tensor) -> Tensor:
        """A Jacobian w.r.t. the pose, ``(*B, *E, e)``, in the state's tangent ``(*B, *E, d)``."""
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.state_space == self.state_space

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.state_space))


class PlanarFrame(PoseFrame):
    """(x, y, θ) on flat ground (module docstring).

    Args:
        state_space: ``PLANAR_POSE`` (``VectorSpace(3, angle_indices=(2,))``) or a
            ``ProductSpace`` whose first component is it (or the spec of one).
    """

    pose_dim = 3

    def __init__(self, state_space: Manifold | Mapping = PLANAR_POSE) -> None:
        space = _as_space(state_space)
        first = space.components[0][1] if isinstance(space, ProductSpace) else space
        if first != PLANAR_POSE:
            raise ValueError(
                "a planar pose needs the state (x, y, θ) = VectorSpace(3, angle_indices=(2,)), "
                f"alone or as the first component of a ProductSpace, got {space!r}"
            )
        self.state_space = space

    def _xyt(self, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        _check_state(state, self.state_space.dim, "(x, y, θ) first")
        return state[..., 0:1], state[..., 1:2], state[..., 2:3]

    def pose(self, state: Tensor) -> tuple[Tensor, Tensor]:
        x, y, theta = self._xyt(state)
        return yaw_rotation(theta[..., 0]), torch.cat((x, y, torch.zeros_like(x)), -1)

    def shared_terms(self, state: Tensor) -> Tensor:
        """(cos θ, sin θ) ``(*B, 2)`` of ``state`` ``(*B, n)``."""
        theta = self._xyt(state)[2]
        return torch.cat((torch.cos(theta), torch.sin(theta)), -1)

    def to_body(
        self, state: Tensor, points: Tensor, terms: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        # Elementwise: c, s and the offsets are (*B, K); no tiny matmuls.
        x, y, theta = self._xyt(state)
        if terms is None:
            c, s = torch.cos(theta), torch.sin(theta)
        else:
            _check_terms(terms, state, 2, "(cos θ, sin θ)")
            c, s = terms[..., 0:1], terms[..., 1:2]
        dx, dy = points[..., 0] - x, points[..., 1] - y
        q_x, q_y = c * dx + s * dy, -s * dx + c * dy
        q = torch.stack((q_x, q_y, points[..., 2].expand_as(q_x)), -1)
        zero = torch.zeros_like(q_x)
        return q, stack_matrix([[-c, -s, q_y], [s, -c, -q_x], [zero, zero, zero]])

    def to_world(self, state: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        x, y, theta = self._xyt(state)
        c, s = torch.cos(theta), torch.sin(theta)
        rx = c * points[..., 0] - s * points[..., 1]
        ry = s * points[..., 0] + c * points[..., 1]
        m = torch.stack((rx + x, ry + y, points[..., 2].expand_as(rx)), -1)
        zero, one = torch.zeros_like(rx), torch.ones_like(rx)
        return m, stack_matrix([[one, zero, -ry], [zero, one, rx], [zero, zero, zero]])

    def embed(self, jac: Tensor, state: Tensor) -> Tensor:
        d = self.state_space.tangent_dim
        if d == 3:
            return jac
        return torch.cat((jac, jac.new_zeros(*jac.shape[:-1], d - 3)), -1)


def _has_position_rotation(space: Manifold) -> bool:
    return (
        isinstance(space, ProductSpace)
        and "p" in space.names
        and "R" in space.names
        and space["p"] == VectorSpace(3)
        and isinstance(space["R"], SO3Space)
    )


class SE3Frame(PoseFrame):
    """A 3-D body pose, SE(3)-first or p/R layout (module docstring).

    Args:
        state_space: ``SE3Space()``, a ``ProductSpace`` whose first component is one, a
            ``ProductSpace`` with components ``p`` (ℝ³) and ``R`` (``SO3Space``), or the
            spec of one of those.
    """

    pose_dim = 6

    def __init__(self, state_space: Manifold | Mapping | None = None) -> None:
        space = SE3Space() if state_space is None else _as_space(state_space)
        first = space.components[0][1] if isinstance(space, ProductSpace) else space
        if not isinstance(first, SE3Space) and not _has_position_rotation(space):
            raise ValueError(
                "state_space must be SE3Space(), a ProductSpace whose first component is "
                "SE3Space() (the pose), or a ProductSpace with components 'p' (VectorSpace(3)) "
                f"and 'R' (SO3Space()), got {space!r}"
            )
        self.state_space = space
        # p/R layout: the two components' (ambient, tangent) slices; None for SE(3) first.
        self._pr = None
        if not isinstance(first, SE3Space):
            self._pr = (space.slices("p"), space.slices("R"))

    def pose(self, state: Tensor) -> tuple[Tensor, Tensor]:
        layout = "[R | p] row-major first" if self._pr is None else "components p, R"
        _check_state(state, self.state_space.dim, f"the pose {layout}")
        if self._pr is not None:
            (p_amb, _), (r_amb, _) = self._pr
            return state[..., r_amb].reshape(*state.shape[:-1], 3, 3), state[..., p_amb]
        top = state[..., :12].reshape(*state.shape[:-1], 3, 4)
        return top[..., :3], top[..., 3]

    def to_body(
        self, state: Tensor, points: Tensor, terms: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        if terms is not None:
            raise ValueError("an SE(3) frame has no shared terms (R and p are state entries)")
        rot, pos = self.pose(state)
        q = torch.einsum("...ji,...kj->...ki", rot, points - pos[..., None, :])
        hat = so3.hat(q)
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        return q, torch.cat((-eye.expand_as(hat), hat), -1)

    def to_world(self, state: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        rot, pos = self.pose(state)
        m = torch.einsum("...ij,...kj->...ki", rot, points) + pos[..., None, :]
        rot_k = rot[..., None, :, :]
        d_rot = -(rot_k @ so3.hat(points))
        return m, torch.cat((rot_k.expand_as(d_rot), d_rot), -1)

    def embed(self, jac: Tensor, state: Tensor) -> Tensor:
        d = self.state_space.tangent_dim
        if self._pr is None:
            if d == 6:
                return jac
            return torch.cat((jac, jac.new_zeros(*jac.shape[:-1], d - 6)), -1)
        rot, _ = self.pose(state)
        (_, p_tan), (_, r_tan) = self._pr
        rot = rot.reshape(rot.shape[:-2] + (1,) * (jac.ndim - rot.ndim) + rot.shape[-2:])
        out = jac.new_zeros(*jac.shape[:-1], d)
        out[..., p_tan] = jac[..., :3] @ rot.mT
        out[..., r_tan] = jac[..., 3:]
        return out


def pose_frame(state_space: Manifold | Mapping | None) -> PoseFrame:
    """The pose frame of a state space: planar (x, y, θ) or SE(3) (module docstring).

    Args:
        state_space: a space (or its spec); None means ``SE3Space()``.
    """
    if state_space is None:
        return SE3Frame()
    space = _as_space(state_space)
    first = space.components[0][1] if isinstance(space, ProductSpace) else space
    if first == PLANAR_POSE:
        return PlanarFrame(space)
    return SE3Frame(space)


def rotation_matrix(value, name: str) -> Tensor:
    """A rotation matrix ``(3, 3)`` of the default dtype (a copy), or a ValueError naming
    ``name``."""
    rot = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if rot.shape != (3, 3) or not torch.isfinite(rot).all():
        raise ValueError(f"{name} must be a finite (3, 3) matrix, got shape {tuple(rot.shape)}")
    eye = torch.eye(3, dtype=rot.dtype)
    if not torch.allclose(rot.mT @ rot, eye, atol=1e-6) or torch.linalg.det(rot) <= 0:
        raise ValueError(f"{name} must be a rotation matrix (orthonormal, det +1)")
    return rot.clone()


class Mount(nn.Module):
    """Where a sensor sits on the body: p_s = A q + c, the extrinsic M = [A | c] (p_sensor =
    M p_body), equivalently the sensor's pose in the body R_s = Aᵀ, t_s = −Aᵀ c.

    Built from M (a camera or lidar extrinsic) it stores A and c; built from a position
    t_s and rotation R_s (a lever arm, a sensor offset, an IMU's axes) it stores those,
    p_s = R_sᵀ(q − t_s). Either way what was given round-trips exactly and the stored
    translation (c, or t_s) may be learned, in meters; the rotation may be learned as a
    body-frame correction R_s = R_s0 exp(φ^) (φ in rad, 0 at the start).

    Args:
        extrinsic: M ``(4, 4)``.
        rotation: R_s ``(3, 3)`` (sensor → body) when ``extrinsic`` is None; default I.
        translation: t_s ``(3,)`` when ``extrinsic`` is None; default 0.
        learn_translation: learn the stored translation.
        learn_rotation: learn φ.
    """

    def __init__(
        self,
        extrinsic=None,
        *,
        rotation=None,
        translation=(0.0, 0.0, 0.0),
        learn_translation: bool = False,
        learn_rotation: bool = False,
    ) -> None:
        super().__init__()
        dtype = torch.get_default_dtype()
        self.from_extrinsic = extrinsic is not None
        if self.from_extrinsic:
            m = check_transform(extrinsic, "extrinsic").to(dtype)
            sensor_from_body, trans = m[:3, :3], m[:3, 3]
        else:
            rot = torch.eye(3) if rotation is None else rotation_matrix(rotation, "rotation")
            sensor_from_body, trans = rot.mT.to(dtype), vector3(translation, "translation")
        self.learn_translation = bool(learn_translation)
        self.learn_rotation = bool(learn_rotation)
        self.register_buffer("rotation0", sensor_from_body.contiguous())
        register_value(self, "translation", trans.clone(), self.learn_translation)
        register_value(
            self, "rotation_correction", torch.zeros(3, dtype=dtype), self.learn_rotation
        )

    def sensor_from_body(self) -> Tensor:
        """A = R_sᵀ = exp(−φ^) A₀, ``(3, 3)``."""
        if not self.learn_rotation:
            return self.rotation0
        return so3.exp(-self.rotation_correction) @ self.rotation0

    def rotation(self) -> Tensor:
        """R_s (sensor → body), ``(3, 3)``."""
        return self.sensor_from_body().mT

    def offset(self) -> Tensor:
        """c, the extrinsic's translation ``(3,)``."""
        if self.from_extrinsic:
            return self.translation
        return -(self.sensor_from_body() @ self.translation)

    def position(self) -> Tensor:
        """t_s, the sensor's position in the body (a lever arm), ``(3,)``."""
        if self.from_extrinsic:
            return -(self.sensor_from_body().mT @ self.translation)
        return self.translation

    def matrix(self) -> Tensor:
        """The extrinsic M = [A | c] (p_sensor = M p_body), ``(4, 4)``."""
        top = torch.cat((self.sensor_from_body(), self.offset()[:, None]), -1)
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype, device=top.device)
        return torch.cat((top, bottom), 0)

    def to_sensor(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """p_s and ∂p_s/∂q = A.

        Args:
            points: q ``(*S, 3)``.

        Returns:
            ``(p_s (*S, 3), A (3, 3))``.
        """
        rot = self.sensor_from_body()
        if self.from_extrinsic:
            return mm(points, rot.mT) + self.translation, rot
        return mm(points - self.translation, rot.mT), rot

    def to_body(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """q = Aᵀ(p_s − c) and ∂q/∂p_s = Aᵀ.

        Args:
            points: p_s ``(*S, 3)``.

        Returns:
            ``(q (*S, 3), Aᵀ (3, 3))``.
        """
        rot = self.sensor_from_body()
        if self.from_extrinsic:
            return (points - self.translation) @ rot, rot.mT
        return points @ rot + self.translation, rot.mT

    def calibration(self, prefix: str) -> list[Calibration]:
        """Its position t_s (m) and, when learned, its rotation R_s as the rotation vector
        log(R_s) (rad), named ``<prefix>.position`` and ``<prefix>.rotation``.

        Both are the sensor's physical pose in the body, not the stored parameters: the
        correction φ is relative to the initial rotation, which an exported extrinsic
        replaces by the learned one (so φ would read 0 after a reload from the YAML, and
        could not be compared with a true extrinsic that differs from the initial one)."""
        out = [
            Calibration(
                f"{prefix}.position",
                self.position(),
                "m",
                self.learn_translation,
                labels_for(3),
                relative_error=False,
            )
        ]
        if self.learn_rotation:
            out.append(
                Calibration(
                    f"{prefix}.rotation",
                    so3.log(self.rotation()),
                    "rad",
                    True,
                    labels_for(3),
                    relative_error=False,
                )
            )
        return out
