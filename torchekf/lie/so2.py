"""Batched SO(2): planar rotations.

Conventions:
    * An angle ``theta`` has shape ``(*B,)``; the rotation matrix is
      ``exp(theta) = [[cos, -sin], [sin, cos]]`` of shape ``(*B, 2, 2)``.
    * ``hat(theta) = [[0, -theta], [theta, 0]]``; ``vee`` inverts it.
    * :func:`log` and :func:`wrap_angle` return angles in ``(-pi, pi]`` (``pi`` stays ``pi``,
      ``-pi`` maps to ``pi``).

All functions broadcast over arbitrary leading dims and are vmap/autograd safe.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["hat", "vee", "exp", "log", "wrap_angle", "compose", "inverse"]


def hat(theta: Tensor) -> Tensor:
    """``theta^ = [[0, -theta], [theta, 0]]``.

    Args:
        theta: Angles, shape ``(*B,)``.

    Returns:
        Skew matrices, shape ``(*B, 2, 2)``.
    """
    o = torch.zeros_like(theta)
    return torch.stack([o, -theta, theta, o], dim=-1).reshape(*theta.shape, 2, 2)


def vee(theta_hat: Tensor) -> Tensor:
    """Inverse of :func:`hat`: ``W[1, 0]``.

    Args:
        theta_hat: Skew matrices, shape ``(*B, 2, 2)``.

    Returns:
        Angles, shape ``(*B,)``.
    """
    return theta_hat[..., 1, 0]


def exp(theta: Tensor) -> Tensor:
    """``exp(theta^) = [[cos theta, -sin theta], [sin theta, cos theta]]``.

    Args:
        theta: Angles, shape ``(*B,)``.

    Returns:
        Rotation matrices, shape ``(*B, 2, 2)``.
    """
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c, -s, s, c], dim=-1).reshape(*theta.shape, 2, 2)


def log(R: Tensor) -> Tensor:
    """``theta = atan2(R[1, 0], R[0, 0])`` in ``(-pi, pi]``.

    Args:
        R: Rotation matrices, shape ``(*B, 2, 2)``.

    Returns:
        Angles, shape ``(*B,)``.
    """
    # atan2(+0, -1) = pi, but atan2(-0., -1) = -pi: wrap so the result is always in (-pi, pi].
    return wrap_angle(torch.atan2(R[..., 1, 0], R[..., 0, 0]))


def wrap_angle(theta: Tensor) -> Tensor:
    """Wrap to ``(-pi, pi]``: ``theta - 2 pi ceil((theta - pi) / (2 pi))``.

    Args:
        theta: Angles, any shape ``(*B,)``.

    Returns:
        Wrapped angles, shape ``(*B,)``; the derivative is 1 everywhere (``ceil`` has zero grad).
    """
    two_pi = 2.0 * math.pi
    out = theta - two_pi * torch.ceil((theta - math.pi) / two_pi)
    # Rounding in the division/subtraction can land on -pi or just outside; fold those back.
    out = torch.where(out <= -math.pi, out + two_pi, out)
    return torch.where(out > math.pi, out - two_pi, out)


def compose(R1: Tensor, R2: Tensor) -> Tensor:
    """Group product ``R1 R2``.

    Args:
        R1: Rotations, shape ``(*B, 2, 2)``.
        R2: Rotations, shape ``(*B, 2, 2)`` (broadcast against ``R1``).

    Returns:
        ``R1 @ R2``, shape ``(*B, 2, 2)``.
    """
    return R1 @ R2


def inverse(R: Tensor) -> Tensor:
    """Group inverse ``R^T``.

    Args:
        R: Rotations, shape ``(*B, 2, 2)``.

    Returns:
        ``R^T``, shape ``(*B, 2, 2)``.
    """
    return R.transpose(-1, -2)
