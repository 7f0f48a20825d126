"""Linear-Gaussian models: with them the EKF is the exact Kalman filter.

* :class:`LinearMotion` — x⁺ = F x + B u (discrete time, F and B given).
* :class:`ConstantVelocity` — per axis (p, v): p⁺ = p + τ v, v⁺ = v (F built from τ at
  run time, so the same model serves any dt); no control input.
* :class:`LinearObservation` — z = H x (one block, K = 1).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from torchekf.lie_spaces import space_from_spec
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.models.base import MotionModel, ObservationModel

__all__ = ["LinearMotion", "ConstantVelocity", "LinearObservation"]


def _matrix(value, name: str, shape: tuple | None = None) -> Tensor:
    t = torch.as_tensor(value)
    if not torch.is_floating_point(t):
        t = t.to(torch.get_default_dtype())
    if t.ndim != 2 or (shape is not None and tuple(t.shape) != shape):
        want = "a matrix" if shape is None else f"shape {shape}"
        raise ValueError(f"{name} must be {want}, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite")
    return t


class LinearMotion(MotionModel):
    """x⁺ = F x + B u.

    Args:
        transition: F ``(n, n)``.
        control_matrix: B ``(n, du)``; None for no control (du = 0 is not allowed, so
            a zero column is used: du = 1).
    """

    def __init__(self, transition, control_matrix=None) -> None:
        super().__init__()
        f = _matrix(transition, "transition")
        n = f.shape[0]
        if f.shape[1] != n:
            raise ValueError(f"transition must be square, got shape {tuple(f.shape)}")
        b = (
            torch.zeros(n, 1, dtype=f.dtype)
            if control_matrix is None
            else _matrix(control_matrix, "control_matrix")
        )
        if b.shape[0] != n:
            raise ValueError(f"control_matrix must have {n} rows, got shape {tuple(b.shape)}")
        self.register_buffer("transition", f)
        self.register_buffer("control_matrix", b)
        self.state_space = VectorSpace(n)
        self.control_dim = b.shape[1]

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        return state @ self.transition.mT + control @ self.control_matrix.mT

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        return self.forward(state, control, dt), self.transition.expand(*state.shape[:-1], -1, -1)


class ConstantVelocity(MotionModel):
    """Constant velocity in ``num_axes`` axes; state (p_1..p_a, v_1..v_a), one dummy control.

    F = [[I, τI], [0, I]]; the control (du = 1) is ignored, so sequences without inputs
    pass zeros.

    Args:
        num_axes: a ≥ 1.
    """

    def __init__(self, num_axes: int = 2) -> None:
        super().__init__()
        if int(num_axes) != num_axes or num_axes < 1:
            raise ValueError(f"num_axes must be a positive integer, got {num_axes!r}")
        self.num_axes = int(num_axes)
        self.state_space = VectorSpace(2 * self.num_axes)
        self.control_dim = 1
        axes = "xyz" if self.num_axes <= 3 else [str(i) for i in range(self.num_axes)]
        self.tangent_names = tuple(f"p{a}" for a in axes[: self.num_axes]) + tuple(
            f"v{a}" for a in axes[: self.num_axes]
        )
        self.position_indices = tuple(range(self.num_axes))

    def transition(self, dt: float, like: Tensor) -> Tensor:
        """F for step τ. Returns ``(2a, 2a)`` with the dtype/device of ``like``."""
        a = self.num_axes
        eye = torch.eye(a, dtype=like.dtype, device=like.device)
        top = torch.cat((eye, dt * eye), 1)
        bottom = torch.cat((torch.zeros_like(eye), eye), 1)
        return torch.cat((top, bottom), 0)

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        return state @ self.transition(dt, state).mT

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        f = self.transition(dt, state)
        return state @ f.mT, f.expand(*state.shape[:-1], -1, -1)


class LinearObservation(ObservationModel):
    """z = H x, a single block (K = 1).

    Args:
        matrix: H ``(m, n)``.
        state_space: the state (default ℝⁿ); a filter needs it equal to its own, so a
            state with angles (e.g. planar (x, y, θ)) passes it here.
    """

    def __init__(self, matrix, state_space: Manifold | Mapping | None = None) -> None:
        super().__init__()
        h = _matrix(matrix, "matrix")
        self.register_buffer("matrix", h)
        space = VectorSpace(h.shape[1]) if state_space is None else state_space
        if isinstance(space, Mapping):
            space = space_from_spec(space)
        if space.dim != h.shape[1] or space.tangent_dim != h.shape[1]:
            raise ValueError(
                f"matrix has {h.shape[1]} columns but state_space {space!r} has dimension "
                f"{space.dim} (tangent {space.tangent_dim}); H acts on vector states"
            )
        self.state_space = space
        self.measurement_space = VectorSpace(h.shape[0])
        self.num_landmarks = 1

    def forward(self, state: Tensor) -> Tensor:
        return (state @ self.matrix.mT)[..., None, :]

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        # One block only: any index selects block 0.
        return self.forward(state), self.matrix.expand(*state.shape[:-1], 1, -1, -1)
