"""Batched SE(3): homogeneous transforms and twists.

Conventions:
    * A pose is a homogeneous matrix ``T = [[R, p], [0, 1]]`` of shape ``(*B, 4, 4)``.
    * A twist is ``xi = (v, w)`` of shape ``(*B, 6)``: translational part FIRST, rotational part
      ``w`` (rotation vector, see :mod:`torchekf.lie.so3`) last, i.e. ``zeta = [v; w]``.
    * ``hat(xi) = [[w^, v], [0, 0]]`` and ``T = exp(hat(xi))``.
    * With this ordering ``Ad_T = [[R, p^ R], [0, R]]`` and ``ad(xi) = [[w^, v^], [0, w^]]``.
    * Right perturbations: ``exp(xi + d) ~= exp(xi) exp(J_r(xi) d)``; left ones
      ``exp(xi + d) ~= exp(J_l(xi) d) exp(xi)``; ``J_r(xi) = J_l(-xi)``.

All functions broadcast over arbitrary leading dims ``*B``, are differentiable and are safe
under ``torch.func.vmap`` / ``jacfwd`` (singular coefficients use Taylor series near 0).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchekf.lie import so3
from torchekf.lie.so3 import _coef_c, _even_fn  # shared safe-series helpers

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "adjoint",
    "curly_hat",
    "left_jacobian",
    "right_jacobian",
    "left_jacobian_inverse",
    "right_jacobian_inverse",
    "compose",
    "inverse",
    "act",
    "from_rotation_translation",
    "rotation",
    "translation",
]

_N = 8
# (t^2 + 2 cos t - 2) / (2 t^4) and (2 t - 3 sin t + t cos t) / (2 t^5), as series in t^2.
_C2 = [(-1) ** k / math.factorial(2 * k + 4) for k in range(_N)]
_C3 = [(-1) ** k * (k + 1) / math.factorial(2 * k + 5) for k in range(_N)]


def _coef_2(t2: Tensor) -> Tensor:
    return _even_fn(t2, lambda t: (t**2 + 2.0 * torch.cos(t) - 2.0) / (2.0 * t**4), _C2)


def _coef_3(t2: Tensor) -> Tensor:
    return _even_fn(
        t2, lambda t: (2.0 * t - 3.0 * torch.sin(t) + t * torch.cos(t)) / (2.0 * t**5), _C3
    )


def _split(xi: Tensor) -> tuple[Tensor, Tensor]:
    return xi[..., :3], xi[..., 3:]


def from_rotation_translation(R: Tensor, p: Tensor) -> Tensor:
    """Build ``T = [[R, p], [0, 1]]``.

    Args:
        R: Rotations, shape ``(*B, 3, 3)``.
        p: Translations, shape ``(*B, 3)`` (broadcast against ``R``).

    Returns:
        Homogeneous transforms, shape ``(*B, 4, 4)``.
    """
    batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), p.expand(*batch, 3)[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = torch.cat([bottom[..., :3], torch.ones_like(bottom[..., 3:])], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def rotation(T: Tensor) -> Tensor:
    """Rotation block ``R`` of ``T``.

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.

    Returns:
        ``R``, shape ``(*B, 3, 3)``.
    """
    return T[..., :3, :3]


def translation(T: Tensor) -> Tensor:
    """Translation ``p`` of ``T``.

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.

    Returns:
        ``p``, shape ``(*B, 3)``.
    """
    return T[..., :3, 3]


def hat(xi: Tensor) -> Tensor:
    """``xi^ = [[w^, v], [0, 0]]`` for ``xi = (v, w)``.

    Args:
        xi: Twists, shape ``(*B, 6)``.

    Returns:
        Matrices in se(3), shape ``(*B, 4, 4)``.
    """
    v, w = _split(xi)
    top = torch.cat([so3.hat(w), v[..., None]], dim=-1)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], dim=-2)


def vee(xi_hat: Tensor) -> Tensor:
    """Inverse of :func:`hat`: ``(X[:3, 3], vee(X[:3, :3]))``.

    Args:
        xi_hat: Matrices in se(3), shape ``(*B, 4, 4)``.

    Returns:
        Twists ``(v, w)``, shape ``(*B, 6)``.
    """
    return torch.cat([xi_hat[..., :3, 3], so3.vee(xi_hat[..., :3, :3])], dim=-1)


def exp(xi: Tensor) -> Tensor:
    """``exp(xi^) = [[exp(w), J_l(w) v], [0, 1]]``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        Transforms, shape ``(*B, 4, 4)``.
    """
    v, w = _split(xi)
    return from_rotation_translation(so3.exp(w), so3.act(so3.left_jacobian(w), v))


def log(T: Tensor) -> Tensor:
    """Inverse of :func:`exp`: ``w = log(R)``, ``v = J_l(w)^{-1} p`` (rotation angle in [0, pi]).

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.

    Returns:
        Twists ``(v, w)``, shape ``(*B, 6)``.
    """
    w = so3.log(rotation(T))
    v = so3.act(so3.left_jacobian_inverse(w), translation(T))
    return torch.cat([v, w], dim=-1)


def _blocks(a: Tensor, b: Tensor, d: Tensor) -> Tensor:
    """``[[a, b], [0, d]]`` from 3x3 blocks of shape ``(*B, 3, 3)``."""
    a, b, d = torch.broadcast_tensors(a, b, d)
    top = torch.cat([a, b], dim=-1)
    bottom = torch.cat([torch.zeros_like(d), d], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def adjoint(T: Tensor) -> Tensor:
    """``Ad_T = [[R, p^ R], [0, R]]`` so that ``T exp(xi) T^{-1} = exp(Ad_T xi)``.

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.

    Returns:
        Adjoint matrices, shape ``(*B, 6, 6)``.
    """
    R = rotation(T)
    return _blocks(R, so3.hat(translation(T)) @ R, R)


def curly_hat(xi: Tensor) -> Tensor:
    """Small adjoint ``ad(xi) = [[w^, v^], [0, w^]]``, so ``ad(xi1) xi2 = [xi1^, xi2^]^v``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        ``ad(xi)``, shape ``(*B, 6, 6)``.
    """
    v, w = _split(xi)
    w_hat = so3.hat(w)
    return _blocks(w_hat, so3.hat(v), w_hat)


def _q_block(v: Tensor, w: Tensor) -> Tensor:
    """Barfoot's ``Q(v, w)`` (State Estimation for Robotics, eq. 7.86):

    ``Q = v^/2 + c1 (w^v^ + v^w^ + w^v^w^) + c2 (w^w^v^ + v^w^w^ - 3 w^v^w^)
    + c3 (w^v^w^w^ + w^w^v^w^)`` with ``c1 = (t - sin t)/t^3``,
    ``c2 = (t^2 + 2 cos t - 2)/(2 t^4)``, ``c3 = (2t - 3 sin t + t cos t)/(2 t^5)``, ``t = |w|``.
    """
    t2 = (w * w).sum(-1)[..., None, None]
    V, W = so3.hat(v), so3.hat(w)
    WV, VW, WW = W @ V, V @ W, W @ W
    WVW = WV @ W
    return (
        0.5 * V
        + _coef_c(t2) * (WV + VW + WVW)
        + _coef_2(t2) * (WW @ V + VW @ W - 3.0 * WVW)
        + _coef_3(t2) * (WVW @ W + WW @ VW)
    )


def left_jacobian(xi: Tensor) -> Tensor:
    """``J_l(xi) = [[J_l(w), Q(v, w)], [0, J_l(w)]]``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        ``J_l(xi)``, shape ``(*B, 6, 6)``.
    """
    v, w = _split(xi)
    J = so3.left_jacobian(w)
    return _blocks(J, _q_block(v, w), J)


def right_jacobian(xi: Tensor) -> Tensor:
    """``J_r(xi) = J_l(-xi)``; ``exp(xi + d) ~= exp(xi) exp(J_r(xi) d)``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        ``J_r(xi)``, shape ``(*B, 6, 6)``.
    """
    return left_jacobian(-xi)


def left_jacobian_inverse(xi: Tensor) -> Tensor:
    """``J_l(xi)^{-1} = [[J^{-1}, -J^{-1} Q J^{-1}], [0, J^{-1}]]`` with ``J = J_l(w)``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        ``J_l(xi)^{-1}``, shape ``(*B, 6, 6)``.
    """
    v, w = _split(xi)
    J_inv = so3.left_jacobian_inverse(w)
    return _blocks(J_inv, -J_inv @ _q_block(v, w) @ J_inv, J_inv)


def right_jacobian_inverse(xi: Tensor) -> Tensor:
    """``J_r(xi)^{-1} = J_l(-xi)^{-1}``.

    Args:
        xi: Twists ``(v, w)``, shape ``(*B, 6)``.

    Returns:
        ``J_r(xi)^{-1}``, shape ``(*B, 6, 6)``.
    """
    return left_jacobian_inverse(-xi)


def compose(T1: Tensor, T2: Tensor) -> Tensor:
    """Group product ``T1 T2``.

    Args:
        T1: Transforms, shape ``(*B, 4, 4)``.
        T2: Transforms, shape ``(*B, 4, 4)`` (broadcast against ``T1``).

    Returns:
        ``T1 @ T2``, shape ``(*B, 4, 4)``.
    """
    return T1 @ T2


def inverse(T: Tensor) -> Tensor:
    """Closed-form inverse ``T^{-1} = [[R^T, -R^T p], [0, 1]]``.

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.

    Returns:
        ``T^{-1}``, shape ``(*B, 4, 4)``.
    """
    Rt = rotation(T).transpose(-1, -2)
    return from_rotation_translation(Rt, -so3.act(Rt, translation(T)))


def act(T: Tensor, p: Tensor) -> Tensor:
    """Transform points: ``R p + t``.

    Args:
        T: Transforms, shape ``(*B, 4, 4)``.
        p: Points, shape ``(*B, 3)`` (broadcast against ``T``).

    Returns:
        Transformed points, shape ``(*B, 3)``.
    """
    return so3.act(rotation(T), p) + translation(T)
