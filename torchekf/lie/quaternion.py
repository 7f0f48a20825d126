"""Batched quaternions, order **wxyz** (scalar first, as in pytorch_kinematics).

Conventions:
    * A quaternion is ``q = (w, x, y, z) = (w, u)`` of shape ``(*B, 4)``; rotations use unit
      quaternions, and ``q`` and ``-q`` are the same rotation.
    * :func:`multiply` is the Hamilton product, so
      ``to_rotation_matrix(multiply(q, p)) = to_rotation_matrix(q) @ to_rotation_matrix(p)``.
    * :func:`exp` maps the *vector part* ``u`` of a pure quaternion ``(0, u)`` of shape
      ``(*B, 3)`` to ``(cos|u|, sin|u| u/|u|)``; a rotation vector ``phi`` corresponds to
      ``exp(phi / 2)``, and the kinematics step ``q_{k+1} = q_k o exp([0, tau w / 2])`` is
      ``multiply(q, exp(tau * w / 2))``. :func:`log` is its inverse and returns the vector part
      (``|log(q)| <= pi``).

All functions broadcast over arbitrary leading dims and are vmap/autograd safe.
"""

from __future__ import annotations

import torch
from pytorch_kinematics.transforms import quaternion_to_matrix
from torch import Tensor

from torchekf.lie.so3 import _coef_a, _coef_b

__all__ = [
    "multiply",
    "conjugate",
    "inverse",
    "normalize",
    "exp",
    "log",
    "to_rotation_matrix",
    "from_rotation_matrix",
    "rotate",
]


def multiply(q: Tensor, p: Tensor) -> Tensor:
    """Hamilton product ``q o p = (q_w p_w - q_u . p_u, q_w p_u + p_w q_u + q_u x p_u)``.

    Args:
        q: Quaternions (wxyz), shape ``(*B, 4)``.
        p: Quaternions (wxyz), shape ``(*B, 4)`` (broadcast against ``q``).

    Returns:
        ``q o p``, shape ``(*B, 4)``.
    """
    qw, qu = q[..., :1], q[..., 1:]
    pw, pu = p[..., :1], p[..., 1:]
    qu, pu = torch.broadcast_tensors(qu, pu)
    w = qw * pw - (qu * pu).sum(-1, keepdim=True)
    u = qw * pu + pw * qu + torch.linalg.cross(qu, pu, dim=-1)
    return torch.cat([w, u], dim=-1)


def conjugate(q: Tensor) -> Tensor:
    """``q* = (w, -u)``.

    Args:
        q: Quaternions (wxyz), shape ``(*B, 4)``.

    Returns:
        Conjugates, shape ``(*B, 4)``.
    """
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def inverse(q: Tensor) -> Tensor:
    """``q^{-1} = q* / |q|^2`` (equals ``q*`` for unit quaternions).

    Args:
        q: Non-zero quaternions (wxyz), shape ``(*B, 4)``.

    Returns:
        Inverses, shape ``(*B, 4)``.
    """
    return conjugate(q) / (q * q).sum(-1, keepdim=True)


def normalize(q: Tensor) -> Tensor:
    """``q / |q|``.

    Args:
        q: Non-zero quaternions, shape ``(*B, 4)``.

    Returns:
        Unit quaternions, shape ``(*B, 4)``.
    """
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def exp(u: Tensor) -> Tensor:
    """Exponential of the pure quaternion ``(0, u)``: ``(cos t, (sin t / t) u)``, ``t = |u|``.

    Args:
        u: Vector parts, shape ``(*B, 3)``.

    Returns:
        Unit quaternions (wxyz), shape ``(*B, 4)``.
    """
    t2 = (u * u).sum(-1, keepdim=True)
    # cos t = 1 - t^2 (1 - cos t)/t^2 avoids sqrt(t2), whose gradient is infinite at 0
    return torch.cat([1.0 - t2 * _coef_b(t2), _coef_a(t2) * u], dim=-1)


# atan(x)/x = sum (-1)^k x^(2k) / (2k + 1), used for |u|^2 / w^2 below _LOG_SMALL.
_ATAN = [1.0, -1 / 3, 1 / 5, -1 / 7, 1 / 9, -1 / 11]
_LOG_SMALL = 1e-4


def log(q: Tensor) -> Tensor:
    """Vector part of ``log(q)`` for a unit quaternion: ``atan2(|u|, w) u / |u|``.

    Inverse of :func:`exp` for ``|u| < pi`` (and ``exp(log(q)) = q`` for every unit ``q``; at
    ``q = -1`` the vector ``(pi, 0, 0)`` is returned). Not canonicalised: ``log(-q) != log(q)``;
    use ``2 * log(q)`` of a ``q`` with ``w >= 0`` for the shortest rotation vector.

    Args:
        q: Unit quaternions (wxyz), shape ``(*B, 4)``.

    Returns:
        Vector parts, shape ``(*B, 3)``, norm in ``[0, pi]``.
    """
    w, u = q[..., :1], q[..., 1:]
    s2 = (u * u).sum(-1, keepdim=True)
    one = torch.ones_like(w)
    small = (w > 0) & (s2 < _LOG_SMALL * w * w)
    # near the identity: atan(s/w)/s = (1/w) atan(x)/x with x^2 = s^2/w^2 (series, no sqrt)
    w_safe = torch.where(small, w, one)
    x2 = torch.where(small, s2 / (w_safe * w_safe), torch.zeros_like(s2))
    series = torch.zeros_like(x2)
    for c in reversed(_ATAN):
        series = series * x2 + c
    s = torch.sqrt(torch.where(small, one, s2).clamp_min(torch.finfo(q.dtype).tiny))
    ratio = torch.where(small, series / w_safe, torch.atan2(s, w) / s)
    # q = -1 (u = 0, w < 0) is exp of any vector of length pi: return pi along x
    minus_one = (s2 == 0) & (w < 0)
    pi_x = torch.zeros_like(u) + torch.tensor([torch.pi, 0.0, 0.0], dtype=u.dtype, device=u.device)
    return torch.where(minus_one, pi_x, ratio * u)


def to_rotation_matrix(q: Tensor) -> Tensor:
    """Rotation matrix of ``q`` (``pytorch_kinematics.transforms.quaternion_to_matrix``):
    ``R = I + 2 w u^ + 2 u^ u^`` for unit ``q`` (non-unit ``q`` is normalised implicitly).

    Args:
        q: Non-zero quaternions (wxyz), shape ``(*B, 4)``.

    Returns:
        Rotation matrices, shape ``(*B, 3, 3)``.
    """
    return quaternion_to_matrix(q)


def from_rotation_matrix(R: Tensor) -> Tensor:
    """Unit quaternion with ``w >= 0`` of a rotation matrix (Shepperd's method).

    The four candidates ``4 w^2 = 1 + tr R``, ``4 x^2 = 1 + R00 - R11 - R22``, ... are formed and
    the largest (always ``>= 1``) is used as divisor, e.g.
    ``q = (4 w^2, R21 - R12, R02 - R20, R10 - R01) / (4 w)``, so no division is ill conditioned
    even at 180 degrees. The result is normalised and its sign fixed so that ``w >= 0``.

    Args:
        R: Rotation matrices, shape ``(*B, 3, 3)``.

    Returns:
        Unit quaternions (wxyz), shape ``(*B, 4)``.
    """
    r = R.reshape(*R.shape[:-2], 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = r.unbind(-1)
    d = torch.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    # Row k is 4 q_k q; the diagonal entries use d directly (not sqrt(d)^2), so unused rows
    # with d <= 0 cannot produce NaN gradients.
    rows = torch.stack(
        [
            torch.stack([d[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, d[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, d[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, d[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    k = d.argmax(dim=-1, keepdim=True)  # (*B, 1); the chosen d_k >= 1
    row = torch.take_along_dim(rows, k[..., None], dim=-2).squeeze(-2)
    dk = torch.take_along_dim(d, k, dim=-1)
    q = row / (2.0 * torch.sqrt(dk))
    q = torch.where(q[..., :1] < 0, -q, q)
    return normalize(q)


def rotate(q: Tensor, p: Tensor) -> Tensor:
    """Rotate points by a unit quaternion, ``q o (0, p) o q*``, computed as
    ``p + w t + u x t`` with ``t = 2 u x p``.

    Args:
        q: Unit quaternions (wxyz), shape ``(*B, 4)``.
        p: Points, shape ``(*B, 3)`` (broadcast against ``q``).

    Returns:
        Rotated points, shape ``(*B, 3)``.
    """
    w, u = q[..., :1], q[..., 1:]
    u, p = torch.broadcast_tensors(u, p)
    t = 2.0 * torch.linalg.cross(u, p, dim=-1)
    return p + w * t + torch.linalg.cross(u, t, dim=-1)
