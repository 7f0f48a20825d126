"""Linear algebra of small matrices, written out entry by entry when compiled.

A filter's matrices are small (d, m ≤ 6 or so) and many: (B, d, d) with B up to 10⁵.
Eager PyTorch runs ``torch.linalg.cholesky_ex``, ``solve_triangular`` and ``bmm`` on
them as calls out to LAPACK / BLAS, one small matrix at a time, and ``torch.compile``
keeps those calls as separate kernels ("externs") that it cannot fuse with anything.
Under ``torch.compile`` (``torch.compiler.is_compiling()``) the functions here instead
write the same algorithms out over the matrices' entries, as elementwise operations on
the batch, which inductor fuses with the rest of the step into a few loops. Eagerly
(the default) they call the library routines: one elementwise operation per matrix
entry would cost more there than LAPACK's loop. The written-out forms are public too
(``written_*``), e.g. to test them against the library's.

The algorithms are the textbook ones LAPACK's unblocked routines use, so both paths
agree to rounding (≈ 1e-16 relative):

* Cholesky A = L Lᵀ, column by column (j = 0 … d−1):
  L_jj = √(A_jj − Σ_{k<j} L_jk²),  L_ij = (A_ij − Σ_{k<j} L_ik L_jk) / L_jj  (i > j);
  it fails where a pivot A_jj − Σ L_jk² is not > 0 (or not finite).
* forward substitution L X = B:  X_i = (B_i − Σ_{k<i} L_ik X_k) / L_ii  (rows of X).
* back substitution U X = B:  X_i = (B_i − Σ_{k>i} U_ik X_k) / U_ii, i from the last.
* product (A B)_ij = Σ_k A_ik B_kj, as a broadcast product summed over k.

All functions take batch-first ``(*S, r, c)`` tensors, with the batch dimensions
broadcast as ``torch.matmul`` does.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "SMALL",
    "cholesky_ex",
    "matmul",
    "solve_lower",
    "solve_upper",
    "written_cholesky",
    "written_matmul",
    "written_out",
    "written_solve",
]

SMALL = 8
"""The largest matrix side written out under ``torch.compile`` (the Cholesky is d³/6
elementwise operations)."""


def written_out(*sides: int) -> bool:
    """Whether this call writes its algorithm out: under ``torch.compile`` and with every
    side ≤ :data:`SMALL`."""
    return torch.compiler.is_compiling() and max(sides) <= SMALL


def matmul(a: Tensor, b: Tensor) -> Tensor:
    """A B. Args: a ``(*S, n, k)``, b ``(*S, k, p)``. Returns ``(*S, n, p)``."""
    if written_out(a.shape[-2], a.shape[-1], b.shape[-1]):
        return written_matmul(a, b)
    return a @ b


def cholesky_ex(mat: Tensor) -> tuple[Tensor, Tensor]:
    """Lower Cholesky factor and where it failed (reads the lower triangle).

    Args: mat A ``(*S, d, d)``, symmetric. Returns ``(L (*S, d, d), failed (*S,) bool)``;
    failed: a pivot was not > 0 or the factor's diagonal is not finite (the factor is
    then unusable there).
    """
    if written_out(mat.shape[-1]):
        return written_cholesky(mat)
    chol, info = torch.linalg.cholesky_ex(mat)
    return chol, (info != 0) | ~torch.isfinite(chol.diagonal(dim1=-2, dim2=-1)).all(-1)


def solve_lower(low: Tensor, rhs: Tensor) -> Tensor:
    """X with L X = B, L lower triangular. Args: low ``(*S, d, d)``, rhs ``(*S, d, c)``.
    Returns ``(*S, d, c)``."""
    if written_out(low.shape[-1], rhs.shape[-1]):
        return written_solve(low, rhs, upper=False)
    return torch.linalg.solve_triangular(low, rhs, upper=False)


def solve_upper(up: Tensor, rhs: Tensor) -> Tensor:
    """X with U X = B, U upper triangular. Args: up ``(*S, d, d)``, rhs ``(*S, d, c)``.
    Returns ``(*S, d, c)``."""
    if written_out(up.shape[-1], rhs.shape[-1]):
        return written_solve(up, rhs, upper=True)
    return torch.linalg.solve_triangular(up, rhs, upper=True)


def written_matmul(a: Tensor, b: Tensor) -> Tensor:
    """:func:`matmul` written out: (A B)_ij = Σ_k A_ik B_kj as a broadcast product."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def written_cholesky(mat: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`cholesky_ex` written out over the entries (module docstring)."""
    d = mat.shape[-1]
    entry = [[mat[..., i, j] for j in range(d)] for i in range(d)]
    low: list[list[Tensor]] = [[entry[0][0]] * d for _ in range(d)]
    failed = torch.zeros_like(entry[0][0], dtype=torch.bool)
    for j in range(d):
        pivot = entry[j][j] - sum((low[j][k] * low[j][k] for k in range(j)), 0.0)
        # ~(pivot > 0) is also true for a NaN pivot; an infinite one fails as LAPACK's
        # factor with an infinite diagonal does.
        failed = failed | ~(pivot > 0) | torch.isinf(pivot)
        low[j][j] = pivot.clamp_min(0.0).sqrt()
        for i in range(j + 1, d):
            dot = sum((low[i][k] * low[j][k] for k in range(j)), 0.0)
            low[i][j] = (entry[i][j] - dot) / low[j][j]
    zero = torch.zeros_like(entry[0][0])
    rows = [torch.stack([low[i][j] if j <= i else zero for j in range(d)], -1) for i in range(d)]
    return torch.stack(rows, -2), failed


def written_solve(tri: Tensor, rhs: Tensor, upper: bool) -> Tensor:
    """:func:`solve_lower` (``upper`` false) or :func:`solve_upper` written out: forward
    or back substitution, one row of X at a time (module docstring)."""
    d = tri.shape[-1]
    batch = torch.broadcast_shapes(tri.shape[:-2], rhs.shape[:-2])
    tri, rhs = tri.expand(*batch, d, d), rhs.expand(*batch, *rhs.shape[-2:])
    x: list[Tensor] = [rhs[..., 0, :]] * d
    for i in reversed(range(d)) if upper else range(d):
        acc = rhs[..., i, :]
        for k in range(i + 1, d) if upper else range(i):
            acc = acc - tri[..., i, k, None] * x[k]
        x[i] = acc / tri[..., i, i, None]
    return torch.stack(x, -2)
