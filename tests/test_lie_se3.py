"""Tests for torchekf.lie.se3 (float64; twists are (v, w), translation first)."""

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays
from torch.func import jacfwd, vmap

from torchekf.lie import se3, so3

D = torch.float64
BATCH_SHAPES = [(), (1,), (3, 2)]
PROP = settings(max_examples=50, deadline=None)
TOL = 1e-10


def twists(rot_bound: float, trans_bound: float = 3.0) -> st.SearchStrategy[torch.Tensor]:
    """(v, w) tensors of shape (*B, 6) with |v_i| <= trans_bound, |w_i| <= rot_bound."""
    bounds = np.array([trans_bound] * 3 + [rot_bound] * 3)

    def build(b):
        unit = arrays(np.float64, (*b, 6), elements=st.floats(-1.0, 1.0))
        return unit.map(lambda a: torch.from_numpy(a * bounds))

    return st.sampled_from(BATCH_SHAPES).flatmap(build)


small_xi = twists(1.8)  # |w| < pi: log(exp(xi)) == xi
any_xi = twists(4.0)


def eye(n: int) -> torch.Tensor:
    return torch.eye(n, dtype=D)


def unit(*v: float) -> torch.Tensor:
    a = torch.tensor(v, dtype=D)
    return a / a.norm()


V0 = torch.tensor([0.7, -1.3, 0.4], dtype=D)
AXES = [unit(1, 0, 0), unit(0, 0, 1), unit(1, 2, -0.5)]
# on both sides of the implementation's branch switches: Taylor series (t^2 = 0.1), the small
# branch of log (sin^2 t = 1e-4) and its near-pi branch (cos t = -0.9)
BRANCH_EDGES = [0.3162, 0.3163, 0.00999, 0.01001, 2.6905, 2.6907]
SPECIAL = [0.0, 1e-9, 1e-5, math.pi - 1e-6, math.pi + 1e-6, *BRANCH_EDGES]
SPECIAL_XI = [
    pytest.param(torch.cat([V0, t * a]), id=f"t={t:.3g},a={i}")
    for t in SPECIAL
    for i, a in enumerate(AXES)
]


def jac_autodiff(xi: torch.Tensor, side: str) -> torch.Tensor:
    """Right: d/dd log(exp(xi)^{-1} exp(xi + d)); left: d/dd log(exp(xi + d) exp(xi)^{-1})."""

    def single(x):
        Tinv = se3.inverse(se3.exp(x))
        if side == "right":
            f = lambda d: se3.log(Tinv @ se3.exp(x + d))  # noqa: E731
        else:
            f = lambda d: se3.log(se3.exp(x + d) @ Tinv)  # noqa: E731
        return jacfwd(f)(torch.zeros_like(x))

    return vmap(single)(xi.reshape(-1, 6)).reshape(*xi.shape, 6)


def central_diff(f, x: torch.Tensor, h: float = 1e-5) -> torch.Tensor:
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


# ---------------------------------------------------------------- hat / vee / exp


@PROP
@given(any_xi)
def test_hat_vee_round_trip_and_layout(xi):
    X = se3.hat(xi)
    torch.testing.assert_close(se3.vee(X), xi, rtol=0, atol=0)
    torch.testing.assert_close(X[..., :3, 3], xi[..., :3], rtol=0, atol=0)  # v first
    torch.testing.assert_close(X[..., :3, :3], so3.hat(xi[..., 3:]), rtol=0, atol=0)
    assert bool((X[..., 3, :] == 0).all())


@PROP
@given(any_xi)
def test_exp_matches_matrix_exponential(xi):
    torch.testing.assert_close(se3.exp(xi), torch.linalg.matrix_exp(se3.hat(xi)), rtol=0, atol=1e-9)


def test_from_rotation_translation_accessors():
    R = so3.exp(torch.tensor([[0.1, 0.2, 0.3], [1.0, -2.0, 0.5]], dtype=D))
    p = torch.tensor([[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]], dtype=D)
    T = se3.from_rotation_translation(R, p)
    assert T.shape == (2, 4, 4)
    torch.testing.assert_close(se3.rotation(T), R, rtol=0, atol=0)
    torch.testing.assert_close(se3.translation(T), p, rtol=0, atol=0)
    torch.testing.assert_close(T[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=D).expand(2, 4))
    # broadcasting: one rotation, many translations
    assert se3.from_rotation_translation(R[0], p).shape == (2, 4, 4)


# ---------------------------------------------------------------- group laws / round trips


@PROP
@given(small_xi)
def test_log_of_exp_is_identity_below_pi(xi):
    torch.testing.assert_close(se3.log(se3.exp(xi)), xi, rtol=0, atol=TOL)


@PROP
@given(any_xi)
def test_exp_of_log_is_identity(xi):
    T = se3.exp(xi)
    torch.testing.assert_close(se3.exp(se3.log(T)), T, rtol=0, atol=TOL)


@PROP
@given(any_xi, any_xi, any_xi)
def test_group_axioms(a, b, c):
    A, B, C = se3.exp(a), se3.exp(b), se3.exp(c)
    I4 = eye(4).expand_as(A)
    torch.testing.assert_close(se3.compose(A, se3.inverse(A)), I4, rtol=0, atol=TOL)
    torch.testing.assert_close(se3.compose(se3.inverse(A), A), I4, rtol=0, atol=TOL)
    torch.testing.assert_close(se3.inverse(A), torch.linalg.inv(A), rtol=0, atol=1e-9)
    left = se3.compose(se3.compose(A, B), C)
    torch.testing.assert_close(left, se3.compose(A, se3.compose(B, C)), rtol=0, atol=TOL)


@PROP
@given(any_xi, any_xi)
def test_retract_local_round_trip(a, b):
    A, B = se3.exp(a), se3.exp(b)
    delta = se3.log(se3.inverse(A) @ B)
    out = A @ se3.exp(delta)
    torch.testing.assert_close(out, B.expand_as(out), rtol=0, atol=TOL)


@PROP
@given(any_xi, st.lists(st.floats(-5, 5), min_size=3, max_size=3))
def test_act_is_homogeneous_multiplication(xi, p):
    T = se3.exp(xi)
    p = torch.tensor(p, dtype=D)
    ph = torch.cat([p, torch.ones(1, dtype=D)])
    torch.testing.assert_close(se3.act(T, p), (T @ ph)[..., :3], rtol=0, atol=TOL)


# ---------------------------------------------------------------- adjoints


@PROP
@given(any_xi, any_xi)
def test_adjoint_conjugation(a, xi):
    T = se3.exp(a)
    ad_xi = (se3.adjoint(T) @ xi[..., None])[..., 0]
    conj = T @ se3.exp(xi) @ se3.inverse(T)
    torch.testing.assert_close(se3.exp(ad_xi), conj, rtol=0, atol=TOL)
    # homomorphism: Ad_{AB} = Ad_A Ad_B
    B = se3.exp(xi)
    torch.testing.assert_close(
        se3.adjoint(T @ B), se3.adjoint(T) @ se3.adjoint(B), rtol=0, atol=TOL
    )


@PROP
@given(any_xi, any_xi)
def test_curly_hat_is_commutator(x1, x2):
    X1, X2 = se3.hat(x1), se3.hat(x2)
    commutator = se3.vee(X1 @ X2 - X2 @ X1)
    torch.testing.assert_close((se3.curly_hat(x1) @ x2[..., None])[..., 0], commutator)
    # ad is the derivative of Ad: Ad(exp(xi)) = matrix_exp(ad(xi))
    torch.testing.assert_close(
        se3.adjoint(se3.exp(x1)), torch.linalg.matrix_exp(se3.curly_hat(x1)), rtol=0, atol=1e-9
    )


# ---------------------------------------------------------------- Jacobians


@PROP
@given(small_xi)
def test_jacobians_match_autodiff(xi):
    torch.testing.assert_close(se3.right_jacobian(xi), jac_autodiff(xi, "right"), rtol=0, atol=TOL)
    torch.testing.assert_close(se3.left_jacobian(xi), jac_autodiff(xi, "left"), rtol=0, atol=TOL)


@PROP
@given(any_xi)
def test_jacobian_inverses_and_identities(xi):
    I6 = eye(6).expand(*xi.shape[:-1], 6, 6)
    ok = xi[..., 3:].norm(dim=-1) < 2 * math.pi - 0.5  # singular at |w| = 2 pi
    for Jinv, J in [
        (se3.right_jacobian_inverse(xi), se3.right_jacobian(xi)),
        (se3.left_jacobian_inverse(xi), se3.left_jacobian(xi)),
    ]:
        torch.testing.assert_close((Jinv @ J)[ok], I6[ok], rtol=0, atol=1e-8)
    # J_l(xi) = Ad(exp(xi)) J_r(xi)
    torch.testing.assert_close(
        se3.left_jacobian(xi), se3.adjoint(se3.exp(xi)) @ se3.right_jacobian(xi), rtol=0, atol=1e-9
    )


@pytest.mark.parametrize(
    "xi",
    [
        torch.tensor([0.5, -1.0, 2.0, 0.4, -1.1, 0.7], dtype=D),
        torch.cat([V0, 2.8 * AXES[2]]),
    ],
)
def test_jacobians_match_finite_differences(xi):
    Tinv = se3.inverse(se3.exp(xi))
    zero = torch.zeros(6, dtype=D)
    fd_r = central_diff(lambda d: se3.log(Tinv @ se3.exp(xi + d)), zero)
    fd_l = central_diff(lambda d: se3.log(se3.exp(xi + d) @ Tinv), zero)
    torch.testing.assert_close(se3.right_jacobian(xi), fd_r, rtol=0, atol=1e-7)
    torch.testing.assert_close(se3.left_jacobian(xi), fd_l, rtol=0, atol=1e-7)


# ---------------------------------------------------------------- singular points


@pytest.mark.parametrize("xi", SPECIAL_XI)
def test_values_gradients_and_jacobians_at_special_angles(xi):
    fns = [
        se3.exp,
        lambda x: se3.log(se3.exp(x)),
        se3.left_jacobian,
        se3.right_jacobian,
        se3.left_jacobian_inverse,
        se3.right_jacobian_inverse,
    ]
    for fn in fns:
        x = xi.clone().requires_grad_(True)
        y = fn(x)
        assert torch.isfinite(y).all()
        weights = torch.linspace(0.5, 1.5, y.numel(), dtype=D).view_as(y)
        (g,) = torch.autograd.grad((y * weights).sum(), x)
        assert torch.isfinite(g).all()
    T = se3.exp(xi).requires_grad_(True)
    (g,) = torch.autograd.grad(se3.log(T).sum(), T)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(se3.exp(se3.log(T)), T, rtol=0, atol=1e-8)
    torch.testing.assert_close(se3.right_jacobian(xi), jac_autodiff(xi, "right"), rtol=0, atol=1e-8)
    torch.testing.assert_close(se3.left_jacobian(xi), jac_autodiff(xi, "left"), rtol=0, atol=1e-8)


# ---------------------------------------------------------------- planar embedding


@pytest.mark.parametrize("omega", [0.0, 1e-9, 0.8, -2.5])
def test_exp_embeds_the_differential_drive_step(omega):
    x, y, th, v, tau = 1.0, -2.0, 0.6, 1.5, 0.1
    T0 = se3.from_rotation_translation(
        so3.exp(torch.tensor([0, 0, th], dtype=D)), torch.tensor([x, y, 0.0], dtype=D)
    )
    T1 = T0 @ se3.exp(tau * torch.tensor([v, 0, 0, 0, 0, omega], dtype=D))
    half = omega * tau / 2
    sinc = math.sin(half) / half if half != 0 else 1.0
    expected = torch.tensor(
        [x + v * tau * sinc * math.cos(th + half), y + v * tau * sinc * math.sin(th + half), 0.0],
        dtype=D,
    )
    torch.testing.assert_close(se3.translation(T1), expected, rtol=0, atol=1e-12)
    rz = so3.exp(torch.tensor([0, 0, th + omega * tau], dtype=D))
    torch.testing.assert_close(se3.rotation(T1), rz, rtol=0, atol=1e-12)
