"""χ² distribution: cdf and quantiles in float64, without SciPy (consistency tests, gates)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["chi2_cdf", "chi2_quantile"]


def chi2_cdf(x: Tensor | float, dof: Tensor | float) -> Tensor:
    """F(x; k) = P(k/2, x/2), the regularised lower incomplete gamma function (float64)."""
    x = torch.as_tensor(x, dtype=torch.float64)
    dof = torch.as_tensor(dof, dtype=torch.float64)
    return torch.special.gammainc(dof / 2, x.clamp_min(0) / 2)


def chi2_quantile(p: float, dof: Tensor | float, iterations: int = 200) -> Tensor:
    """The χ² quantile x with F(x; k) = p, by bisection in float64 (accurate to
    ≈ 1e-10 relative, the accuracy of ``torch.special.gammainc``).

    The bracket starts from the Wilson–Hilferty approximation
    x ≈ k (1 − 2/(9k) + z √(2/(9k)))³, z the standard normal quantile, widened until it
    contains the root.

    Args:
        p: probability in (0, 1).
        dof: degrees of freedom k > 0, any shape.
        iterations: bisection steps (200 halvings reach float64 resolution).

    Returns:
        Quantiles of ``dof``'s shape.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    dof = torch.as_tensor(dof, dtype=torch.float64)
    if (dof <= 0).any():
        raise ValueError("dof must be > 0")
    z = math.sqrt(2.0) * torch.special.erfinv(torch.tensor(2.0 * p - 1.0, dtype=torch.float64))
    c = 2.0 / (9.0 * dof)
    guess = (dof * (1.0 - c + z * c.sqrt()).clamp_min(1e-3) ** 3).clamp_min(1e-300)
    lo, hi = guess / 2, guess * 2
    for _ in range(60):
        low_bad = chi2_cdf(lo, dof) > p
        high_bad = chi2_cdf(hi, dof) < p
        if not (low_bad.any() or high_bad.any()):
            break
        lo = torch.where(low_bad, lo / 4, lo)
        hi = torch.where(high_bad, hi * 4, hi)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = chi2_cdf(mid, dof) < p
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)
