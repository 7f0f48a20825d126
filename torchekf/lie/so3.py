"""Batched SO(3): rotation matrices and rotation vectors.

Conventions:
    * A rotation is a matrix ``R`` of shape ``(*B, 3, 3)``; its tangent (rotation vector) is
      ``phi`` of shape ``(*B, 3)``, angle ``theta = |phi|``, and ``R = exp(hat(phi))``.
    * ``hat(phi) @ p == cross(phi, p)``.
    * Right perturbations: ``exp(phi + d) ~= exp(phi) @ exp(J_r(phi) d)`` and left ones
      ``exp(phi + d) ~= exp(J_l(phi) d) @ exp(phi)``, with ``J_r(phi) = J_l(-phi)``.
    * ``log`` returns angles in ``[0, pi]``; at exactly ``pi`` either of the two valid axes may
      be returned.

Every function broadcasts over arbitrary leading dims ``*B``, is differentiable and is safe
under ``torch.func.vmap`` / ``jacfwd``: singular expressions such as ``sin(t)/t`` are evaluated
through :func:`_even_fn`, which substitutes a safe argument into the closed form and uses a
Taylor series near zero, so neither values nor gradients become NaN/inf.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from torchekf.small_linalg import matmul

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "left_jacobian",
    "right_jacobian",
    "left_jacobian_inverse",
    "right_jacobian_inverse",
    "compose",
    "inverse",
    "act",
    "adjoint",
    "orthonormalize",
]

# Below this value of theta^2 the Taylor series (8 terms, truncation error < 1e-20) replaces the
# closed form; above it the closed forms lose at most ~1e-14 to cancellation.
_SERIES_T2 = 0.1
_N_TERMS = 8

_A = [(-1) ** k / math.factorial(2 * k + 1) for k in range(_N_TERMS)]  # sin t / t
_B = [(-1) ** k / math.factorial(2 * k + 2) for k in range(_N_TERMS)]  # (1 - cos t) / t^2
_C = [(-1) ** k / math.factorial(2 * k + 3) for k in range(_N_TERMS)]  # (t - sin t) / t^3
# (1 - (t/2) cot(t/2)) / t^2
_D = [
    1 / 12,
    1 / 720,
    1 / 30240,
    1 / 1209600,
    1 / 47900160,
    691 / 1307674368000,
    1 / 74724249600,
    3617 / 10670622842880000,
]


def _even_fn(t2: Tensor, closed: Callable[[Tensor], Tensor], coeffs: Sequence[float]) -> Tensor:
    """Evaluate an even function f(t) given as a function of ``t2 = t^2``, safely near 0.

    ``closed`` receives ``t = sqrt(t2)`` on a *safe* input (1 where the series is used), so the
    discarded branch of ``torch.where`` never produces NaN/inf values or gradients.
    """
    small = t2 < _SERIES_T2
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    series = torch.zeros_like(t2)
    for c in reversed(coeffs):  # Horner in t2
        series = series * t2 + c
    return torch.where(small, series, closed(t))


def _coef_a(t2: Tensor) -> Tensor:
    """``sin(t) / t`` as a function of ``t2 = t^2`` (shape preserved)."""
    return _even_fn(t2, lambda t: torch.sin(t) / t, _A)


def _coef_b(t2: Tensor) -> Tensor:
    """``(1 - cos t) / t^2`` as a function of ``t2``; uses ``2 sin^2(t/2)`` (no cancellation)."""
    return _even_fn(t2, lambda t: 2.0 * torch.sin(0.5 * t) ** 2 / t**2, _B)


def _coef_c(t2: Tensor) -> Tensor:
    """``(t - sin t) / t^3`` as a function of ``t2``."""
    return _even_fn(t2, lambda t: (t - torch.sin(t)) / t**3, _C)


def _coef_d(t2: Tensor) -> Tensor:
    """``(1 - (t/2) cot(t/2)) / t^2`` as a function of ``t2`` (singular only at t = 2 pi)."""
    return _even_fn(
        t2, lambda t: (1.0 - 0.5 * t * torch.cos(0.5 * t) / torch.sin(0.5 * t)) / t**2, _D
    )


def hat(phi: Tensor) -> Tensor:
    """Skew-symmetric matrix of a vector: ``hat(phi) @ p = phi x p``.

    Args:
        phi: Vectors, shape ``(*B, 3)``.

    Returns:
        ``[[0, -z, y], [z, 0, -x], [-y, x, 0]]``, shape ``(*B, 3, 3)``.
    """
    x, y, z = phi.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*phi.shape[:-1], 3, 3)


def vee(omega_hat: Tensor) -> Tensor:
    """Inverse of :func:`hat`: ``(W[2,1], W[0,2], W[1,0])``.

    Args:
        omega_hat: Skew-symmetric matrices, shape ``(*B, 3, 3)``.

    Returns:
        Vectors, shape ``(*B, 3)``.
    """
    return torch.stack([omega_hat[..., 2, 1], omega_hat[..., 0, 2], omega_hat[..., 1, 0]], dim=-1)


def _eye_like(m: Tensor) -> Tensor:
    return torch.eye(m.shape[-1], dtype=m.dtype, device=m.device).expand_as(m)


def exp(phi: Tensor) -> Tensor:
    """Rodrigues' formula ``exp(phi^) = I + (sin t / t) phi^ + ((1 - cos t) / t^2) phi^2``.

    Args:
        phi: Rotation vectors, shape ``(*B, 3)``; ``t = |phi|``.

    Returns:
        Rotation matrices, shape ``(*B, 3, 3)``.
    """
    t2 = (phi * phi).sum(-1)[..., None, None]
    k = hat(phi)
    return _eye_like(k) + _coef_a(t2) * k + _coef_b(t2) * (k @ k)


# Near-identity series for t / sin t in s2 = sin^2 t: arcsin(s)/s (valid for t < pi/2).
_ASIN = [1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152, 63 / 2816]
_LOG_SMALL_S2 = 1e-4  # series truncation < 1e-24 below this
_LOG_NEAR_PI_COS = -0.9  # cos t below this: axis from the symmetric part (t > ~154 deg)


def log(R: Tensor) -> Tensor:
    """Rotation vector ``phi`` with ``exp(phi) = R`` and ``|phi|`` in ``[0, pi]``.

    With ``w = vee(R - R^T) / 2 = sin(t) a`` and ``cos t = (tr R - 1) / 2``,
    ``t = atan2(|w|, cos t)``:

    * generic: ``phi = t / sin(t) * w``;
    * ``t -> 0``: ``phi = w * arcsin(s)/s`` as a series in ``s^2 = |w|^2``;
    * ``t -> pi`` (``w`` carries no axis information):
      ``(R + R^T)/2 = cos t I + (1 - cos t) a a^T``, so ``a`` is the column of ``a a^T`` with
      the largest diagonal divided by the square root of that diagonal, with the sign for which
      ``a . w >= 0``; then ``phi = t a``.

    Args:
        R: Rotation matrices, shape ``(*B, 3, 3)``.

    Returns:
        Rotation vectors, shape ``(*B, 3)``.
    """
    w = 0.5 * vee(R - R.transpose(-1, -2))
    c = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5).clamp(-1.0, 1.0)
    s2 = (w * w).sum(-1)
    # clamp_min keeps sqrt's gradient finite at s2 = 0 (there it is zero, and masked anyway)
    s = torch.sqrt(s2.clamp_min(torch.finfo(R.dtype).tiny))
    theta = torch.atan2(s, c)
    small = (s2 < _LOG_SMALL_S2) & (c > 0)
    near_pi = c < _LOG_NEAR_PI_COS
    generic = ~(small | near_pi)
    one = torch.ones_like(s)

    # t -> 0
    series = torch.zeros_like(s2)
    for coef in reversed(_ASIN):
        series = series * s2 + coef
    phi_small = series[..., None] * w

    # generic: safe inputs outside the branch
    ratio = torch.where(generic, theta, one) / torch.where(generic, s, one)
    phi_generic = ratio[..., None] * w

    # t -> pi
    sym = 0.5 * (R + R.transpose(-1, -2))
    one_minus_c = torch.where(near_pi, 1.0 - c, one)[..., None, None]  # ~2 inside the branch
    aat = (sym - c[..., None, None] * _eye_like(sym)) / one_minus_c
    diag = aat.diagonal(dim1=-2, dim2=-1)
    k = diag.argmax(dim=-1, keepdim=True)  # (*B, 1)
    row = torch.take_along_dim(aat, k[..., None], dim=-2).squeeze(-2)  # symmetric: row = column
    dk = torch.take_along_dim(diag, k, dim=-1).squeeze(-1)  # >= 1/3 inside the branch
    axis = row / torch.sqrt(torch.where(near_pi, dk, one))[..., None]
    sign = torch.where((axis * w).sum(-1) < 0, -one, one)
    phi_pi = (sign * theta)[..., None] * axis

    return torch.where(
        small[..., None], phi_small, torch.where(near_pi[..., None], phi_pi, phi_generic)
    )


def left_jacobian(phi: Tensor) -> Tensor:
    """Left Jacobian ``J_l = I + ((1 - cos t)/t^2) phi^ + ((t - sin t)/t^3) phi^2``.

    Args:
        phi: Rotation vectors, shape ``(*B, 3)``.

    Returns:
        ``J_l(phi)``, shape ``(*B, 3, 3)``.
    """
    t2 = (phi * phi).sum(-1)[..., None, None]
    k = hat(phi)
    return _eye_like(k) + _coef_b(t2) * k + _coef_c(t2) * (k @ k)


def right_jacobian(phi: Tensor) -> Tensor:
    """Right Jacobian ``J_r(phi) = J_l(-phi)``; ``exp(phi + d) ~= exp(phi) exp(J_r(phi) d)``.

    Args:
        phi: Rotation vectors, shape ``(*B, 3)``.

    Returns:
        ``J_r(phi)``, shape ``(*B, 3, 3)``.
    """
    return left_jacobian(-phi)


def left_jacobian_inverse(phi: Tensor) -> Tensor:
    """``J_l^{-1} = I - phi^/2 + ((1 - (t/2) cot(t/2)) / t^2) phi^2`` (finite for t < 2 pi).

    Args:
        phi: Rotation vectors, shape ``(*B, 3)``.

    Returns:
        ``J_l(phi)^{-1}``, shape ``(*B, 3, 3)``.
    """
    t2 = (phi * phi).sum(-1)[..., None, None]
    k = hat(phi)
    return _eye_like(k) - 0.5 * k + _coef_d(t2) * (k @ k)


def right_jacobian_inverse(phi: Tensor) -> Tensor:
    """``J_r^{-1}(phi) = J_l^{-1}(-phi)``.

    Args:
        phi: Rotation vectors, shape ``(*B, 3)``.

    Returns:
        ``J_r(phi)^{-1}``, shape ``(*B, 3, 3)``.
    """
    return left_jacobian_inverse(-phi)


def compose(R1: Tensor, R2: Tensor) -> Tensor:
    """Group product ``R1 R2``.

    Args:
        R1: Rotations, shape ``(*B, 3, 3)``.
        R2: Rotations, shape ``(*B, 3, 3)`` (broadcast against ``R1``).

    Returns:
        ``R1 @ R2``, shape ``(*B, 3, 3)``.
    """
    return R1 @ R2


def inverse(R: Tensor) -> Tensor:
    """Group inverse ``R^{-1} = R^T``.

    Args:
        R: Rotations, shape ``(*B, 3, 3)``.

    Returns:
        ``R^T``, shape ``(*B, 3, 3)``.
    """
    return R.transpose(-1, -2)


def act(R: Tensor, p: Tensor) -> Tensor:
    """Rotate points: ``R p``.

    Args:
        R: Rotations, shape ``(*B, 3, 3)``.
        p: Points, shape ``(*B, 3)`` (broadcast against ``R``).

    Returns:
        Rotated points, shape ``(*B, 3)``.
    """
    return (R @ p[..., None])[..., 0]


def adjoint(R: Tensor) -> Tensor:
    """Adjoint ``Ad_R = R``, i.e. ``R exp(phi) R^T = exp(R phi)``.

    Args:
        R: Rotations, shape ``(*B, 3, 3)``.

    Returns:
        ``R``, shape ``(*B, 3, 3)``.
    """
    return R


ORTHONORMALIZE_STEPS = 3
"""Newton–Schulz steps of :func:`orthonormalize`: from a drift ‖E‖ = 1e-2 they reach
17·(1e-2)⁸ ≈ 2e-15, float64's rounding."""


def orthonormalize(R: Tensor, steps: int = ORTHONORMALIZE_STEPS) -> Tensor:
    """The rotation nearest to a nearly orthonormal matrix (its polar factor), by
    Newton–Schulz steps ``R_{k+1} = R_k (3 I − R_kᵀ R_k) / 2``.

    For ``R = Q (I + E)`` with Q a rotation and E symmetric (the drift), a step maps E
    to ≈ −3/2 E²: the error falls as ‖E‖, 1.5 ‖E‖², 3.4 ‖E‖⁴, 17 ‖E‖⁸ over three steps,
    and a rotation is a fixed point (exact up to rounding). Two 3 × 3 products and two
    elementwise operations per step, against ≈ 90 operations for a round trip through
    the unit quaternion: the filter applies it to every new mean.
    The step keeps the sign of det R: it is for matrices near SO(3) (det > 0, singular
    values within (0, √3) for convergence), not for projecting arbitrary matrices.

    Args:
        R: Nearly orthonormal matrices, shape ``(*B, 3, 3)``.
        steps: how many Newton–Schulz steps.

    Returns:
        Orthonormal matrices, shape ``(*B, 3, 3)``.
    """
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    for _ in range(steps):
        R = matmul(R, 1.5 * eye - 0.5 * matmul(R.mT, R))
    return R
