"""Batched SE(2): planar poses.

Conventions:
    * A pose is a homogeneous matrix ``T = [[R, p], [0, 1]]`` of shape ``(*B, 3, 3)``.
    * A tangent vector is ``xi = (v_x, v_y, w)`` of shape ``(*B, 3)`` (translation first),
      ``hat(xi) = [[0, -w, v_x], [w, 0, v_y], [0, 0, 0]]`` and ``T = exp(hat(xi))``.
    * ``Ad_T = [[R, (p_y, -p_x)^T], [0, 1]]`` so that ``T exp(xi) T^{-1} = exp(Ad_T xi)``.

For a differential-drive robot with speed ``v`` and yaw rate ``w`` over a step ``tau``,
``T_k @ exp(tau * (v, 0, w))`` is the exact (constant-twist) motion update.

All functions broadcast over arbitrary leading dims and are vmap/autograd safe; the functions
``sin(w)/w`` etc. use Taylor series near ``w = 0`` (see :mod:`torchekf.lie.so3`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchekf.lie import so2
from torchekf.lie.so3 import _coef_a, _coef_b, _coef_d

__all__ = ["hat", "vee", "exp", "log", "adjoint", "compose", "inverse", "act"]


def _homogeneous(R: Tensor, p: Tensor) -> Tensor:
    """``[[R, p], [0, 1]]`` from ``R`` ``(*B, 2, 2)`` and ``p`` ``(*B, 2)``."""
    batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    top = torch.cat([R.expand(*batch, 2, 2), p.expand(*batch, 2)[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = torch.cat([bottom[..., :2], torch.ones_like(bottom[..., 2:])], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def hat(xi: Tensor) -> Tensor:
    """``xi^ = [[0, -w, v_x], [w, 0, v_y], [0, 0, 0]]``.

    Args:
        xi: Tangent vectors ``(v_x, v_y, w)``, shape ``(*B, 3)``.

    Returns:
        Matrices in se(2), shape ``(*B, 3, 3)``.
    """
    top = torch.cat([so2.hat(xi[..., 2]), xi[..., :2, None]], dim=-1)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], dim=-2)


def vee(xi_hat: Tensor) -> Tensor:
    """Inverse of :func:`hat`: ``(X[0, 2], X[1, 2], X[1, 0])``.

    Args:
        xi_hat: Matrices in se(2), shape ``(*B, 3, 3)``.

    Returns:
        Tangent vectors ``(v_x, v_y, w)``, shape ``(*B, 3)``.
    """
    return torch.stack([xi_hat[..., 0, 2], xi_hat[..., 1, 2], xi_hat[..., 1, 0]], dim=-1)


def exp(xi: Tensor) -> Tensor:
    """``exp(xi^) = [[R(w), V(w) v], [0, 1]]`` with
    ``V(w) = [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]]``.

    Args:
        xi: Tangent vectors ``(v_x, v_y, w)``, shape ``(*B, 3)``.

    Returns:
        Poses, shape ``(*B, 3, 3)``.
    """
    vx, vy, w = xi.unbind(-1)
    w2 = w * w
    a = _coef_a(w2)  # sin w / w
    b = w * _coef_b(w2)  # (1 - cos w) / w, finite at w = 0
    p = torch.stack([a * vx - b * vy, b * vx + a * vy], dim=-1)
    return _homogeneous(so2.exp(w), p)


def log(T: Tensor) -> Tensor:
    """Inverse of :func:`exp`: ``w = log(R)`` in ``(-pi, pi]``, ``v = V(w)^{-1} p`` with
    ``V(w)^{-1} = [[h, w/2], [-w/2, h]]``, ``h = (w/2) cot(w/2)``.

    Args:
        T: Poses, shape ``(*B, 3, 3)``.

    Returns:
        Tangent vectors ``(v_x, v_y, w)``, shape ``(*B, 3)``.
    """
    w = so2.log(T[..., :2, :2])
    px, py = T[..., 0, 2], T[..., 1, 2]
    h = 1.0 - w * w * _coef_d(w * w)  # (w/2) cot(w/2) = 1 - w^2 D(w^2)
    half = 0.5 * w
    return torch.stack([h * px + half * py, -half * px + h * py, w], dim=-1)


def adjoint(T: Tensor) -> Tensor:
    """``Ad_T = [[R, (p_y, -p_x)^T], [0, 1]]`` so that ``T exp(xi) T^{-1} = exp(Ad_T xi)``.

    Args:
        T: Poses, shape ``(*B, 3, 3)``.

    Returns:
        Adjoint matrices, shape ``(*B, 3, 3)``.
    """
    p = torch.stack([T[..., 1, 2], -T[..., 0, 2]], dim=-1)
    return _homogeneous(T[..., :2, :2], p)


def compose(T1: Tensor, T2: Tensor) -> Tensor:
    """Group product ``T1 T2``.

    Args:
        T1: Poses, shape ``(*B, 3, 3)``.
        T2: Poses, shape ``(*B, 3, 3)`` (broadcast against ``T1``).

    Returns:
        ``T1 @ T2``, shape ``(*B, 3, 3)``.
    """
    return T1 @ T2


def inverse(T: Tensor) -> Tensor:
    """Closed-form inverse ``[[R^T, -R^T p], [0, 1]]``.

    Args:
        T: Poses, shape ``(*B, 3, 3)``.

    Returns:
        ``T^{-1}``, shape ``(*B, 3, 3)``.
    """
    Rt = T[..., :2, :2].transpose(-1, -2)
    return _homogeneous(Rt, -(Rt @ T[..., :2, 2:])[..., 0])


def act(T: Tensor, p: Tensor) -> Tensor:
    """Transform planar points: ``R p + t``.

    Args:
        T: Poses, shape ``(*B, 3, 3)``.
        p: Points, shape ``(*B, 2)`` (broadcast against ``T``).

    Returns:
        Transformed points, shape ``(*B, 2)``.
    """
    return (T[..., :2, :2] @ p[..., None])[..., 0] + T[..., :2, 2]
