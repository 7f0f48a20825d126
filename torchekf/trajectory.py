"""World-frame poses and position covariances of filter states, whatever the state layout.

The one place that knows how each state space holds a pose (exports and plots go
through it):

* **planar pose** ``VectorSpace(3, angle_indices=(2,))``, (x, y, θ): p = (x, y, 0),
  R = R_z(θ); the tangent is the world-frame (δx, δy, δθ).
* **SE(3) first** (``SE3Space`` alone or first in a ``ProductSpace``): the top 3×4
  ``[R | p]`` row-major; the tangent's translation ρ is in the *body* frame, so the
  world-frame position covariance is R Σ_ρ Rᵀ.
* **p / R components** (``ProductSpace`` with ``p`` ∈ ℝ³ and ``R`` ∈ SO(3), the
  quadrotor / IMU states): world-frame p and δp.
* **any other vector state**: the motion model's ``position_indices`` (padded to 3-D
  with zeros) and no orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchekf.lie import quaternion
from torchekf.lie_spaces import ProductSpace, SE3Space, SO3Space
from torchekf.manifolds import VectorSpace

__all__ = ["PoseLayout", "pose_layout", "world_poses", "position_covariance", "yaw_matrix"]


@dataclass(frozen=True)
class PoseLayout:
    """Where a state keeps its pose.

    Attributes:
        kind: ``planar``, ``se3``, ``pr`` or ``vector``.
        offset: ambient index of the SE(3) block (``se3``).
        position: ambient indices of p (``pr``, ``vector``).
        rotation: ambient slice of R row-major (``pr``).
        tangent_position: tangent indices of the position error.
    """

    kind: str
    offset: int = 0
    position: tuple[int, ...] = ()
    rotation: slice | None = None
    tangent_position: tuple[int, ...] = ()

    @property
    def has_orientation(self) -> bool:
        return self.kind != "vector"


def pose_layout(motion) -> PoseLayout:
    """The :class:`PoseLayout` of a motion model's state space."""
    space = motion.state_space
    if isinstance(space, VectorSpace) and space.dim == 3 and space.angle_indices == (2,):
        return PoseLayout("planar", position=(0, 1), tangent_position=(0, 1))
    if isinstance(space, SE3Space):
        return PoseLayout("se3", tangent_position=(0, 1, 2))
    if isinstance(space, ProductSpace):
        first = space.components[0][1]
        if isinstance(first, SE3Space):
            return PoseLayout("se3", tangent_position=(0, 1, 2))
        names = space.names
        if "p" in names and "R" in names and isinstance(space["R"], SO3Space):
            p_amb, p_tan = space.slices("p")
            r_amb, _ = space.slices("R")
            return PoseLayout(
                "pr",
                position=tuple(range(space.dim))[p_amb],
                rotation=r_amb,
                tangent_position=tuple(range(space.tangent_dim))[p_tan],
            )
    index = tuple(getattr(motion, "position_indices", ()))
    if not index:
        raise ValueError(
            f"{type(motion).__name__}'s state has no pose: neither a planar pose, an SE(3) "
            "pose, p/R components, nor position_indices"
        )
    return PoseLayout("vector", position=index, tangent_position=index)


def yaw_matrix(theta: Tensor) -> Tensor:
    """R_z(θ). Args: theta ``(*B,)``. Returns ``(*B, 3, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rows = (torch.stack((c, -s, zero), -1), torch.stack((s, c, zero), -1))
    return torch.stack((*rows, torch.stack((zero, zero, one), -1)), -2)


def world_poses(motion, mean: Tensor) -> tuple[Tensor, Tensor | None]:
    """World positions and orientations of states.

    Args:
        motion: the motion model (for its state space).
        mean: states ``(*B, n)``.

    Returns:
        ``(p (*B, 3), q (*B, 4) as (x, y, z, w) or None)``: None when the state has no
        orientation (``vector`` layout).
    """
    layout = pose_layout(motion)
    if layout.kind == "planar":
        zero = torch.zeros_like(mean[..., 0])
        p = torch.stack((mean[..., 0], mean[..., 1], zero), -1)
        half = mean[..., 2] / 2
        return p, torch.stack((zero, zero, torch.sin(half), torch.cos(half)), -1)
    if layout.kind == "vector":
        pos = mean[..., list(layout.position)]
        pad = mean.new_zeros(*mean.shape[:-1], 3 - pos.shape[-1]) if pos.shape[-1] < 3 else None
        return (pos[..., :3] if pad is None else torch.cat((pos, pad), -1)), None
    if layout.kind == "se3":
        top = mean[..., layout.offset : layout.offset + 12].reshape(*mean.shape[:-1], 3, 4)
        rot, p = top[..., :3], top[..., 3]
    else:
        rot = mean[..., layout.rotation].reshape(*mean.shape[:-1], 3, 3)
        p = mean[..., list(layout.position)]
    wxyz = quaternion.from_rotation_matrix(rot)
    return p, torch.cat((wxyz[..., 1:], wxyz[..., :1]), -1)


def position_covariance(motion, mean: Tensor, cov: Tensor) -> Tensor:
    """World-frame covariance of the position (2×2 for a planar pose, else 3×3 or k×k).

    Args:
        motion: the motion model.
        mean: states ``(*B, n)``.
        cov: tangent covariances ``(*B, d, d)``.

    Returns:
        ``(*B, k, k)``.
    """
    layout = pose_layout(motion)
    idx = list(layout.tangent_position)
    block = cov[..., idx, :][..., idx]
    if layout.kind == "se3":
        top = mean[..., layout.offset : layout.offset + 12].reshape(*mean.shape[:-1], 3, 4)
        rot = top[..., :3]
        return rot @ block @ rot.mT
    return block
