"""Augment a motion model with random-walk states (sensor biases, slowly drifting offsets).

For a base model x⁺ = f(x, u, τ) and extra vector components b₁ … b_J:

    (x, b)⁺ = (f(x, u, τ), b)      and the process noise makes each b a random walk,
    b_{t+1} = b_t + w_t,  w_t ~ N(0, Q_b)  (Q_b: the b-block of the filter's Q).

The state space is a :class:`~torchekf.lie_spaces.ProductSpace`: the base's components
(or one component ``"x"`` when the base space is not a product) followed by the extra
``(name, ℝ^k)`` components. The Jacobian is block diagonal, F = diag(F_base, I), and the
control Jacobian is G = (G_base; 0).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import torch
from torch import Tensor

from torchekf.lie_spaces import ProductSpace
from torchekf.manifolds import VectorSpace
from torchekf.models.base import MotionModel
from torchekf.parameters import Calibration

__all__ = ["RandomWalkStates"]


class RandomWalkStates(MotionModel):
    """A base motion model plus constant-in-the-mean (random-walk) vector states.

    Args:
        base: the motion model of the physical state (in a spec: its mapping with
            ``class``).
        states: name → size of each extra component, in order, e.g.
            ``{"b_g": 3, "b_a": 3}`` for gyroscope and accelerometer biases.

    State ``(*B, n_base + Σ k_j)``; control ``(*B, du_base)``.
    """

    def __init__(self, base: MotionModel, states: Mapping[str, int]) -> None:
        super().__init__()
        if not isinstance(base, MotionModel):
            raise TypeError(f"base must be a MotionModel, got {type(base).__name__}")
        if not isinstance(states, Mapping) or not states:
            raise ValueError(f"states must be a non-empty mapping name -> size, got {states!r}")
        space = base.state_space
        parts = list(space.components) if isinstance(space, ProductSpace) else [("x", space)]
        taken = {name for name, _ in parts}
        self.extra_sizes: dict[str, int] = {}
        for name, size in states.items():
            if not isinstance(name, str) or name in taken:
                raise ValueError(
                    f"states: {name!r} must be a new component name; the base has {sorted(taken)}"
                )
            if isinstance(size, bool) or not isinstance(size, int) or size < 1:
                raise ValueError(f"states[{name!r}] must be a positive integer size, got {size!r}")
            taken.add(name)
            self.extra_sizes[name] = size
            parts.append((name, VectorSpace(size)))
        self.base = base
        self.state_space = ProductSpace(parts)
        self.control_dim = base.control_dim
        self.base_dim = space.dim
        self.base_tangent_dim = space.tangent_dim
        base_names = getattr(base, "tangent_names", None)
        if base_names is None or len(base_names) != self.base_tangent_dim:
            base_names = tuple(f"x_{i}" for i in range(self.base_tangent_dim))
        extra_names = []
        for name, size in self.extra_sizes.items():
            labels = "xyz" if size == 3 else [str(i) for i in range(size)]
            extra_names += [f"{name}_{label}" for label in labels]
        self.tangent_names = tuple(base_names) + tuple(extra_names)
        if hasattr(base, "position_indices"):
            self.position_indices = tuple(base.position_indices)

    def _split(self, state: Tensor) -> tuple[Tensor, Tensor]:
        n = self.state_space.dim
        if not isinstance(state, Tensor) or state.shape[-1:] != (n,):
            shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
            raise ValueError(
                f"state must have shape (*B, {n}) (the base state, then "
                f"{list(self.extra_sizes)}), got {shape}"
            )
        return state[..., : self.base_dim], state[..., self.base_dim :]

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """(f(x, u, τ), b). Args: state ``(*B, n)``, control ``(*B, du)``. Returns ``(*B, n)``."""
        x, b = self._split(state)
        nxt = self.base(x, control, dt)
        return torch.cat((nxt, b.expand(*nxt.shape[:-1], b.shape[-1])), -1)

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """``(x⁺ (*B, n), F = diag(F_base, I) (*B, d, d))``."""
        x, b = self._split(state)
        nxt, F_base = self.base.jacobian(x, control, dt)
        batch = nxt.shape[:-1]
        d, db = self.state_space.tangent_dim, self.base_tangent_dim
        F = F_base.new_zeros(*batch, d, d)
        F[..., :db, :db] = F_base
        F[..., db:, db:] = torch.eye(d - db, dtype=F.dtype, device=F.device)
        return torch.cat((nxt, b.expand(*batch, b.shape[-1])), -1), F

    def control_jacobian(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """G = (G_base; 0), shape ``(*B, d, du)``; needs the base's ``control_jacobian``."""
        if not hasattr(self.base, "control_jacobian"):
            raise NotImplementedError(f"{type(self.base).__name__} has no control_jacobian")
        x, _ = self._split(state)
        G_base = self.base.control_jacobian(x, control, dt)
        extra = self.state_space.tangent_dim - self.base_tangent_dim
        pad = G_base.new_zeros(*G_base.shape[:-2], extra, G_base.shape[-1])
        return torch.cat((G_base, pad), -2)

    def calibration(self) -> list[Calibration]:
        """The base model's values (its own spec carries them: no argument here)."""
        return [replace(c, arg=None) for c in self.base.calibration()]
