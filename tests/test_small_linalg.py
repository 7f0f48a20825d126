"""The written-out small-matrix algebra that the compiled step uses, against LAPACK / BLAS:
factors, solves and products to rounding, failures where LAPACK fails, gradients equal
to the library's, and the dispatch (library eagerly, written out under torch.compile)."""

import pytest
import torch

from torchekf import small_linalg
from torchekf.small_linalg import (
    written_cholesky,
    written_matmul,
    written_out,
    written_solve,
)


def spd(*shape: int, seed: int = 0) -> torch.Tensor:
    """Random symmetric positive-definite matrices ``(*shape[:-1], d, d)`` with condition
    numbers up to ≈ 1e3."""
    gen = torch.Generator().manual_seed(seed)
    *batch, d = shape
    a = torch.randn(*batch, d, d, generator=gen, dtype=torch.float64)
    scale = torch.logspace(0, 1.5, d, dtype=torch.float64)
    return a @ torch.diag_embed(scale**2) @ a.mT + 1e-3 * torch.eye(d, dtype=torch.float64)


@pytest.mark.parametrize("d", [1, 2, 3, 4, 6, 8])
def test_written_cholesky_is_lapacks_factor(d):
    mat = spd(50, d, seed=d)
    low, failed = written_cholesky(mat)
    ref = torch.linalg.cholesky(mat)
    assert not failed.any()
    assert torch.equal(low.triu(1), torch.zeros_like(low))  # lower triangular
    # Two backward-stable factorisations of A differ by O(κ(A) ε) relative (forward
    # error); their products L Lᵀ both reproduce A to O(ε).
    kappa = torch.linalg.cond(mat)[:, None, None]
    eps = torch.finfo(mat.dtype).eps
    rel = (low - ref).abs() / ref.abs().amax((-2, -1), keepdim=True)
    assert bool((rel <= 4 * d * kappa * eps).all())
    assert torch.allclose(low @ low.mT, mat, rtol=1e-12, atol=1e-12 * float(mat.abs().max()))


def test_written_cholesky_reads_only_the_lower_triangle():
    mat = spd(10, 4, seed=1)
    scrambled = mat.tril() + 7.0 * torch.ones_like(mat).triu(1)
    assert torch.equal(written_cholesky(scrambled)[0], written_cholesky(mat)[0])


def test_written_cholesky_fails_where_lapack_fails():
    mat = spd(6, 3, seed=2)
    mat[1] = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))  # indefinite
    mat[2, 2, 2] = float("nan")
    mat[3, 0, 0] = float("inf")
    mat[4] = torch.zeros(3, 3, dtype=torch.float64)  # semidefinite: a zero pivot
    _, failed = written_cholesky(mat)
    _, lapack_failed = small_linalg.cholesky_ex(mat)  # eager: LAPACK
    assert failed.tolist() == [False, True, True, True, True, False]
    assert torch.equal(failed, lapack_failed)


@pytest.mark.parametrize("upper", [False, True])
@pytest.mark.parametrize("d, cols", [(1, 1), (3, 1), (3, 4), (6, 6)])
def test_written_solve_is_solve_triangular(d, cols, upper):
    low = torch.linalg.cholesky(spd(20, d, seed=d + cols))
    tri = low.mT if upper else low
    rhs = torch.randn(20, d, cols, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    x = written_solve(tri, rhs, upper=upper)
    ref = torch.linalg.solve_triangular(tri, rhs, upper=upper)
    assert float((x - ref).abs().max()) <= 1e-12 * float(ref.abs().max())


def test_written_solve_and_matmul_broadcast_like_torch():
    low = torch.linalg.cholesky(spd(3, seed=4))  # (3, 3), no batch
    rhs = torch.randn(5, 2, 3, 2, dtype=torch.float64)
    assert torch.allclose(
        written_solve(low, rhs, upper=False),
        torch.linalg.solve_triangular(low, rhs, upper=False),
        rtol=1e-12,
        atol=1e-12,
    )
    a, b = torch.randn(5, 1, 3, 4, dtype=torch.float64), torch.randn(2, 4, 6, dtype=torch.float64)
    assert written_matmul(a, b).shape == (5, 2, 3, 6)
    assert torch.allclose(written_matmul(a, b), a @ b, rtol=1e-13, atol=1e-13)


def test_written_forms_have_the_librarys_gradients():
    """Autograd through the written-out Cholesky, solve and product equals autograd
    through LAPACK / BLAS (the compiled step's gradients reach Q, R and intrinsics
    through these)."""
    mat = spd(7, 3, seed=5).requires_grad_(True)
    rhs = torch.randn(7, 3, 2, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(7, 3, 2, dtype=torch.float64)

    def loss(chol, solve, product):
        low = chol(mat)
        x = solve(low, rhs)
        return (product(low, x) * weights).sum() + torch.log(low.diagonal(dim1=-2, dim2=-1)).sum()

    written = loss(
        lambda m: written_cholesky(m)[0],
        lambda low, r: written_solve(low, r, upper=False),
        written_matmul,
    )
    library = loss(
        torch.linalg.cholesky,
        lambda low, r: torch.linalg.solve_triangular(low, r, upper=False),
        torch.matmul,
    )
    grads = torch.autograd.grad(written, (mat, rhs))
    ref = torch.autograd.grad(library, (mat, rhs))
    # LAPACK's Cholesky gradient is symmetrised; the written one reads the lower triangle
    # only, so compare what a symmetric input sees: the symmetrised gradient.
    sym = (grads[0] + grads[0].mT) / 2
    assert torch.allclose(sym, (ref[0] + ref[0].mT) / 2, rtol=1e-10, atol=1e-10)
    assert torch.allclose(grads[1], ref[1], rtol=1e-10, atol=1e-10)


def test_library_eagerly_written_out_under_torch_compile():
    assert not written_out(3)
    seen = []

    def probe(mat):
        seen.append(written_out(3))
        seen.append(written_out(small_linalg.SMALL + 1))
        low, _ = small_linalg.cholesky_ex(mat)
        return small_linalg.solve_upper(low.mT, small_linalg.matmul(low, mat))

    mat = spd(4, 3, seed=6)
    compiled = torch.compile(probe, fullgraph=True, dynamic=False)(mat)
    assert seen == [True, False]
    assert torch.allclose(compiled, probe(mat), rtol=1e-12, atol=1e-12)
