"""Tests for torchekf.lie.so3 (float64 throughout)."""

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays
from torch.func import jacfwd, vmap

from torchekf.lie import so3

D = torch.float64
BATCH_SHAPES = [(), (1,), (3, 2)]
PROP = settings(max_examples=50, deadline=None)
TOL = 1e-10


def vectors(dim: int, bound: float) -> st.SearchStrategy[torch.Tensor]:
    """Tensors of shape (*B, dim), B drawn from BATCH_SHAPES, entries in [-bound, bound]."""
    return st.sampled_from(BATCH_SHAPES).flatmap(
        lambda b: arrays(np.float64, (*b, dim), elements=st.floats(-bound, bound)).map(
            torch.from_numpy
        )
    )


# |phi| <= 1.8 * sqrt(3) = 3.118 < pi, so log(exp(phi)) must return phi itself.
small_phi = vectors(3, 1.8)
any_phi = vectors(3, 4.0)  # angles up to ~6.9 rad: log wraps them


def eye(n: int = 3) -> torch.Tensor:
    return torch.eye(n, dtype=D)


def unit(*v: float) -> torch.Tensor:
    a = torch.tensor(v, dtype=D)
    return a / a.norm()


AXES = [unit(1, 0, 0), unit(0, 1, 0), unit(0, 0, 1), unit(1, 2, -0.5), unit(-0.3, 0.1, 0.9)]
# angle 0, tiny, and within 1e-6 of pi (both sides), on several axes
# on both sides of the implementation's branch switches: Taylor series (t^2 = 0.1), the small
# branch of log (sin^2 t = 1e-4) and its near-pi branch (cos t = -0.9)
BRANCH_EDGES = [0.3162, 0.3163, 0.00999, 0.01001, 2.6905, 2.6907]
SPECIAL = [0.0, 1e-9, 1e-5, math.pi - 1e-6, math.pi - 1e-9, math.pi + 1e-6, *BRANCH_EDGES]
SPECIAL_PHI = [
    pytest.param(t * a, id=f"t={t:.3g},a={i}") for t in SPECIAL for i, a in enumerate(AXES)
]


def right_jac_autodiff(phi: torch.Tensor) -> torch.Tensor:
    """d/dd log(exp(phi)^{-1} exp(phi + d)) at d = 0, batched via vmap."""

    def single(p):
        return jacfwd(lambda d: so3.log(so3.inverse(so3.exp(p)) @ so3.exp(p + d)))(
            torch.zeros_like(p)
        )

    flat = phi.reshape(-1, 3)
    return vmap(single)(flat).reshape(*phi.shape, 3)


def left_jac_autodiff(phi: torch.Tensor) -> torch.Tensor:
    """d/dd log(exp(phi + d) exp(phi)^{-1}) at d = 0."""

    def single(p):
        return jacfwd(lambda d: so3.log(so3.exp(p + d) @ so3.inverse(so3.exp(p))))(
            torch.zeros_like(p)
        )

    return vmap(single)(phi.reshape(-1, 3)).reshape(*phi.shape, 3)


def central_diff(f, x: torch.Tensor, h: float = 1e-5) -> torch.Tensor:
    """Central finite-difference Jacobian of f: R^n -> R^m at an unbatched x."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


# ---------------------------------------------------------------- hat / vee / exp


@PROP
@given(small_phi, vectors(3, 5.0))
def test_hat_is_cross_product_and_vee_inverts(phi, p):
    p = p[(0,) * (p.dim() - 1)]  # one point, broadcast against any batch
    torch.testing.assert_close(so3.hat(phi) @ p, torch.linalg.cross(phi, p.expand_as(phi)))
    torch.testing.assert_close(so3.vee(so3.hat(phi)), phi, rtol=0, atol=0)
    W = so3.hat(phi)
    torch.testing.assert_close(W, -W.transpose(-1, -2), rtol=0, atol=0)


def series_expm(a: torch.Tensor) -> torch.Tensor:
    """exp(A) of ``(*B, n, n)`` by scaling and squaring the power series: A / 2^s with
    ‖A / 2^s‖_max ≤ 1/4, Σ_{k ≤ 20} (A / 2^s)^k / k! (truncation < 1e-20), then squared s
    times. The reference, because ``torch.linalg.matrix_exp`` itself is off by up to
    2e-10 in float64 at some small angles (|φ| = 0.0469 about x: 1.8e-10, where this
    series and the closed form cos / sin agree to rounding)."""
    norm = float(a.abs().amax()) if a.numel() else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    x = a / 2.0**s
    term = torch.eye(a.shape[-1], dtype=a.dtype).expand_as(a)
    total = term
    for k in range(1, 21):
        term = term @ x / k
        total = total + term
    for _ in range(s):
        total = total @ total
    return total


@PROP
@given(any_phi)
def test_exp_matches_matrix_exponential(phi):
    R = so3.exp(phi)
    torch.testing.assert_close(R, series_expm(so3.hat(phi)), rtol=0, atol=TOL)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye().expand_as(R), rtol=0, atol=TOL)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(phi.shape[:-1], dtype=D))


# ---------------------------------------------------------------- group laws / round trips


@PROP
@given(small_phi)
def test_log_of_exp_is_identity_below_pi(phi):
    torch.testing.assert_close(so3.log(so3.exp(phi)), phi, rtol=0, atol=TOL)


@PROP
@given(any_phi)
def test_exp_of_log_is_identity(phi):
    R = so3.exp(phi)
    out = so3.log(R)
    assert bool((out.norm(dim=-1) <= math.pi + 1e-12).all())
    torch.testing.assert_close(so3.exp(out), R, rtol=0, atol=TOL)


@PROP
@given(any_phi, any_phi, any_phi)
def test_group_axioms(a, b, c):
    A, B, C = so3.exp(a), so3.exp(b), so3.exp(c)
    batch = torch.broadcast_shapes(A.shape, B.shape, C.shape)
    torch.testing.assert_close(so3.compose(A, so3.inverse(A)), eye().expand_as(A), atol=TOL, rtol=0)
    torch.testing.assert_close(so3.compose(so3.inverse(A), A), eye().expand_as(A), atol=TOL, rtol=0)
    left = so3.compose(so3.compose(A, B), C)
    right = so3.compose(A, so3.compose(B, C))
    assert left.shape == batch
    torch.testing.assert_close(left, right, rtol=0, atol=TOL)


@PROP
@given(any_phi, any_phi)
def test_retract_local_round_trip(a, b):
    A, B = so3.exp(a), so3.exp(b)
    delta = so3.log(so3.inverse(A) @ B)
    torch.testing.assert_close(
        A @ so3.exp(delta), B.expand_as(A @ so3.exp(delta)), atol=TOL, rtol=0
    )


@PROP
@given(any_phi, vectors(3, 5.0))
def test_act_and_adjoint(phi, p):
    p = p[(0,) * (p.dim() - 1)]
    R = so3.exp(phi)
    torch.testing.assert_close(so3.act(R, p), (R @ p[:, None])[..., 0], rtol=0, atol=0)
    # R exp(psi) R^T = exp(Ad_R psi) with Ad_R = R
    psi = torch.tensor([0.3, -0.2, 0.5], dtype=D)
    lhs = R @ so3.exp(psi) @ so3.inverse(R)
    torch.testing.assert_close(lhs, so3.exp(so3.adjoint(R) @ psi), rtol=0, atol=TOL)


# ---------------------------------------------------------------- Jacobians


@PROP
@given(small_phi)
def test_right_left_jacobians_match_autodiff(phi):
    torch.testing.assert_close(so3.right_jacobian(phi), right_jac_autodiff(phi), rtol=0, atol=TOL)
    torch.testing.assert_close(so3.left_jacobian(phi), left_jac_autodiff(phi), rtol=0, atol=TOL)


@PROP
@given(any_phi)
def test_jacobian_inverses_and_identities(phi):
    I = eye().expand(*phi.shape[:-1], 3, 3)
    Jr, Jl = so3.right_jacobian(phi), so3.left_jacobian(phi)
    angle_ok = phi.norm(dim=-1) < 2 * math.pi - 0.5  # J is singular at 2 pi
    for Jinv, J in [(so3.right_jacobian_inverse(phi), Jr), (so3.left_jacobian_inverse(phi), Jl)]:
        torch.testing.assert_close((Jinv @ J)[angle_ok], I[angle_ok], rtol=0, atol=1e-9)
    # J_l(phi) = exp(phi) J_r(phi)
    torch.testing.assert_close(Jl, so3.exp(phi) @ Jr, rtol=0, atol=TOL)


@pytest.mark.parametrize("phi", [torch.tensor([0.4, -1.1, 0.7], dtype=D), 2.5 * AXES[3]])
def test_jacobians_match_finite_differences(phi):
    R = so3.exp(phi)
    fd_r = central_diff(lambda d: so3.log(R.T @ so3.exp(phi + d)), torch.zeros(3, dtype=D))
    fd_l = central_diff(lambda d: so3.log(so3.exp(phi + d) @ R.T), torch.zeros(3, dtype=D))
    torch.testing.assert_close(so3.right_jacobian(phi), fd_r, rtol=0, atol=1e-7)
    torch.testing.assert_close(so3.left_jacobian(phi), fd_l, rtol=0, atol=1e-7)
    # log's own derivative along the group: d/dd log(exp(phi) exp(d)) = J_r^{-1}(phi)
    fd_inv = central_diff(lambda d: so3.log(R @ so3.exp(d)), torch.zeros(3, dtype=D))
    torch.testing.assert_close(so3.right_jacobian_inverse(phi), fd_inv, rtol=0, atol=1e-7)


# ---------------------------------------------------------------- singular points


@pytest.mark.parametrize("phi", SPECIAL_PHI)
def test_values_and_gradients_finite_at_special_angles(phi):
    fns = [
        so3.exp,
        lambda p: so3.log(so3.exp(p)),
        so3.left_jacobian,
        so3.right_jacobian,
        so3.left_jacobian_inverse,
        so3.right_jacobian_inverse,
    ]
    for fn in fns:
        x = phi.clone().requires_grad_(True)
        y = fn(x)
        assert torch.isfinite(y).all()
        (g,) = torch.autograd.grad(
            (y * torch.linspace(0.5, 1.5, y.numel(), dtype=D).view_as(y)).sum(), x
        )
        assert torch.isfinite(g).all()
    # gradients of log taken directly w.r.t. the matrix entries
    R = so3.exp(phi).requires_grad_(True)
    (g,) = torch.autograd.grad(so3.log(R).sum(), R)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("phi", SPECIAL_PHI)
def test_jacobians_correct_at_special_angles(phi):
    torch.testing.assert_close(so3.right_jacobian(phi), right_jac_autodiff(phi), rtol=0, atol=1e-9)
    torch.testing.assert_close(so3.left_jacobian(phi), left_jac_autodiff(phi), rtol=0, atol=1e-9)
    # derivative of log through its near-0 / near-pi branches
    if phi.norm() < math.pi:
        R = so3.exp(phi)
        jac_log = jacfwd(lambda d: so3.log(R @ so3.exp(d)))(torch.zeros(3, dtype=D))
        torch.testing.assert_close(jac_log, so3.right_jacobian_inverse(phi), rtol=0, atol=1e-6)


@pytest.mark.parametrize("axis", AXES)
@pytest.mark.parametrize("offset", [0.0, 1e-9, 1e-7, 1e-6, -1e-6])
def test_log_near_pi_returns_the_right_axis(axis, offset):
    theta = math.pi - offset
    R = so3.exp(theta * axis)
    phi = so3.log(R)
    torch.testing.assert_close(so3.exp(phi), R, rtol=0, atol=1e-8)
    torch.testing.assert_close(phi.norm(), torch.tensor(min(theta, 2 * math.pi - theta), dtype=D))
    if offset > 0:  # strictly below pi the answer is unique
        torch.testing.assert_close(phi, theta * axis, rtol=0, atol=1e-8)
    elif offset < 0:  # just above pi: the same rotation about -axis
        torch.testing.assert_close(phi, -(2 * math.pi - theta) * axis, rtol=0, atol=1e-8)
    else:  # exactly pi: either sign of the axis is valid
        assert min((phi - theta * axis).abs().max(), (phi + theta * axis).abs().max()) < 1e-8


def test_log_at_exactly_pi_from_exact_matrix():
    # R = 2 a a^T - I is a rotation by exactly pi (no rounding in the skew part)
    for a in AXES:
        R = 2 * torch.outer(a, a) - eye()
        phi = so3.log(R)
        torch.testing.assert_close(so3.exp(phi), R, rtol=0, atol=1e-12)
        torch.testing.assert_close(phi.norm(), torch.tensor(math.pi, dtype=D))


def test_log_small_angle_accuracy():
    for t in [1e-12, 1e-9, 1e-6, 1e-3, 0.0099, 0.0101]:
        phi = t * AXES[3]
        torch.testing.assert_close(so3.log(so3.exp(phi)), phi, rtol=1e-12, atol=1e-20)


# ---------------------------------------------------------------- orthonormalize


def drifted(gen: torch.Generator, size: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations Q (8, 3, 3) and Q (I + E), E symmetric with ‖E‖₂ = size."""
    rot = so3.exp(torch.randn(8, 3, generator=gen, dtype=D))
    sym = torch.randn(8, 3, 3, generator=gen, dtype=D)
    sym = sym + sym.mT
    sym = size * sym / torch.linalg.matrix_norm(sym, ord=2)[:, None, None]
    return rot, rot @ (eye() + sym)


def test_orthonormalize_keeps_rotations_and_reaches_the_polar_factor():
    """A rotation is a fixed point (to rounding); from a drift ‖E‖ = 1e-2 three steps
    give an orthonormal matrix with det +1 to 1e-14, equal to Q — the polar factor of
    Q (I + E), E symmetric: the nearest rotation — to 1e-14; each step maps the error
    ε = ‖R_kᵀR_k − I‖ to ≈ 3/4 ε² (E to −3/2 E², and RᵀR − I ≈ 2E), the quadratic rate
    the docstring's bound rests on."""
    gen = torch.Generator().manual_seed(21)
    rot, near = drifted(gen, 1e-2)
    torch.testing.assert_close(so3.orthonormalize(rot), rot, atol=1e-15, rtol=0)
    out = so3.orthonormalize(near)
    torch.testing.assert_close(out.mT @ out, eye().expand(8, 3, 3), atol=1e-14, rtol=0)
    torch.testing.assert_close(torch.linalg.det(out), torch.ones(8, dtype=D), atol=1e-14, rtol=0)
    torch.testing.assert_close(out, rot, atol=1e-14, rtol=0)
    errors = [
        float(torch.linalg.matrix_norm(r.mT @ r - eye(), ord=2).max())
        for r in (so3.orthonormalize(near, steps) for steps in (0, 1, 2))
    ]
    assert 1.9e-2 < errors[0] < 2.1e-2
    for before, after in zip(errors, errors[1:]):
        assert 0.6 * before**2 < after < 0.9 * before**2, errors


def test_orthonormalize_keeps_a_reflection_and_passes_tangent_directions():
    """The step keeps det's sign (why the simulator tests it on its own); its derivative
    at a rotation is the identity on tangent directions R δ^ (so gradients through the
    filter's normalisation of an exactly propagated mean are unchanged), and it removes
    a symmetric (normal) direction R S to first order."""
    gen = torch.Generator().manual_seed(22)
    flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=D))
    rot, _ = drifted(gen, 0.0)
    torch.testing.assert_close(so3.orthonormalize(rot @ flip), rot @ flip, atol=1e-15, rtol=0)
    delta = torch.randn(8, 3, generator=gen, dtype=D)
    sym = torch.randn(8, 3, 3, generator=gen, dtype=D)
    sym = sym + sym.mT
    for direction, expected in ((rot @ so3.hat(delta), rot @ so3.hat(delta)), (rot @ sym, 0 * sym)):
        _, tangent = torch.func.jvp(so3.orthonormalize, (rot,), (direction,))
        torch.testing.assert_close(tangent, expected, atol=1e-13, rtol=0)
