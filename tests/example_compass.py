"""A user-written sensor in one file, as the README's "write your own model" describes:
a compass measuring the heading θ of a planar robot. No analytic Jacobian: the filter
takes H from torch.func per sample, and no spec(): the constructor arguments are
recorded, so it exports and reloads by its dotted path. Used by tests/test_user_model.py."""

from __future__ import annotations

from torch import Tensor

from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.models import PLANAR_POSE, ObservationModel


class Compass(ObservationModel):
    """z = θ + bias (wrapped), one block of one angle.

    Args:
        bias: a fixed heading offset in radians.
    """

    def __init__(self, bias: float = 0.0) -> None:
        super().__init__()
        self.bias = float(bias)
        self.state_space = PLANAR_POSE
        self.measurement_space = VectorSpace(1, angle_indices=(0,))
        self.num_landmarks = 1

    def forward(self, state: Tensor) -> Tensor:
        return wrap_angle(state[..., 2:3] + self.bias)[..., None, :]
