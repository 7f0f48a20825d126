"""State and measurement spaces: where means live and how errors are measured.

An EKF on a manifold keeps its covariance in the tangent space. A space provides

* ``retract(x, δ)`` — move a point ``x`` by a tangent vector ``δ`` (x ⊕ δ),
* ``local(x, y)`` — the tangent vector from ``x`` to ``y`` (y ⊖ x),

with ``retract(x, local(x, y)) == y``. The filter core only uses these two maps and
``tangent_dim``; vector spaces with wrapped angle components are provided here, and
Lie-group spaces plug in through the same interface.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["Manifold", "VectorSpace", "wrap_angle"]


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to the half-open interval (−π, π].

    Implements ``π − ((π − a) mod 2π)``, which keeps π at π and maps −π to π; the
    derivative is 1 everywhere (no clamping), so gradients pass through unchanged.

    Args:
        angle: angles in radians, any shape ``(*)``.

    Returns:
        Wrapped angles, shape ``(*)``.
    """
    return math.pi - torch.remainder(math.pi - angle, 2.0 * math.pi)


class Manifold(ABC):
    """A space of points with a retraction and its local inverse.

    Attributes:
        dim: number of components of a point (its ambient representation).
        tangent_dim: dimension of the tangent space (the size of covariances).
    """

    dim: int
    tangent_dim: int

    @abstractmethod
    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        """x ⊕ δ. Args: x ``(*B, dim)``, delta ``(*B, tangent_dim)``. Returns ``(*B, dim)``."""

    @abstractmethod
    def local(self, x: Tensor, y: Tensor) -> Tensor:
        """y ⊖ x. Args: x, y ``(*B, dim)``. Returns ``(*B, tangent_dim)``."""

    @abstractmethod
    def spec(self) -> dict:
        """A plain-data description of the space (for export)."""

    def normalize(self, x: Tensor) -> Tensor:
        """Project a point that drifted numerically back onto the manifold (identity here).

        The filter applies it to every new mean, so group states (rotations) stay valid
        over long float32 runs. Args: x ``(*B, dim)``. Returns ``(*B, dim)``.
        """
        return x


class VectorSpace(Manifold):
    """ℝⁿ in which the components ``angle_indices`` are angles wrapped to (−π, π].

    ``retract(x, δ) = wrap(x + δ)`` and ``local(x, y) = wrap(y − x)`` on the angle
    components (plain addition / subtraction elsewhere), so an angular error of
    359° is −1°.

    Args:
        dim: number of components n.
        angle_indices: indices of components that are angles.
    """

    def __init__(self, dim: int, angle_indices: Sequence[int] = ()) -> None:
        if int(dim) != dim or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        angle_indices = tuple(int(i) for i in angle_indices)
        for i in angle_indices:
            if not 0 <= i < dim:
                raise ValueError(f"angle_indices entry {i} is outside [0, {dim})")
        if len(set(angle_indices)) != len(angle_indices):
            raise ValueError(f"angle_indices has duplicates: {angle_indices}")
        self.dim = int(dim)
        self.tangent_dim = int(dim)
        self.angle_indices = angle_indices

    def _wrap(self, v: Tensor) -> Tensor:
        if not self.angle_indices:
            return v
        if len(self.angle_indices) == self.dim:
            return wrap_angle(v)
        if len(self.angle_indices) == 1:
            # One angle (a heading): wrapped alone and put in place by a comparison of
            # component indices, so that compiled code computes its remainder only, where
            # a mask (below) is data read at run time and every component's is computed
            # (eager: 12.6 against 13.4 µs at B = 1, 45 against 67 µs at B = 4096, n = 3).
            (i,) = self.angle_indices
            index = torch.arange(self.dim, device=v.device)
            return torch.where(index == i, wrap_angle(v[..., i : i + 1]), v)
        # Several: one mask, a few operations whatever their number (a slice per angle
        # costs ≈ 11 µs each in eager mode).
        is_angle = torch.zeros(self.dim, dtype=torch.bool, device=v.device)
        is_angle[list(self.angle_indices)] = True
        return torch.where(is_angle, wrap_angle(v), v)

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        return self._wrap(x + delta)

    def local(self, x: Tensor, y: Tensor) -> Tensor:
        return self._wrap(y - x)

    def spec(self) -> dict:
        return {"type": "vector", "dim": self.dim, "angle_indices": list(self.angle_indices)}

    def __repr__(self) -> str:
        return f"VectorSpace(dim={self.dim}, angle_indices={self.angle_indices})"

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, VectorSpace)
            and other.dim == self.dim
            and other.angle_indices == self.angle_indices
        )

    def __hash__(self) -> int:
        return hash((self.dim, self.angle_indices))
