"""Tests for torchekf.lie.so2 and torchekf.lie.se2 (float64)."""

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays

from torchekf.lie import se2, so2

D = torch.float64
BATCH_SHAPES = [(), (1,), (3, 2)]
PROP = settings(max_examples=50, deadline=None)
TOL = 1e-10


def tensors(tail: tuple[int, ...], bound: float) -> st.SearchStrategy[torch.Tensor]:
    return st.sampled_from(BATCH_SHAPES).flatmap(
        lambda b: arrays(np.float64, (*b, *tail), elements=st.floats(-bound, bound)).map(
            torch.from_numpy
        )
    )


def se2_tangents(rot_bound: float) -> st.SearchStrategy[torch.Tensor]:
    scale = torch.tensor([4.0, 4.0, rot_bound], dtype=D)
    return tensors((3,), 1.0).map(lambda x: x * scale)


angles = tensors((), 20.0)
small_xi = se2_tangents(math.pi - 1e-3)
any_xi = se2_tangents(10.0)


def t(x: float) -> torch.Tensor:
    return torch.tensor(x, dtype=D)


# ---------------------------------------------------------------- SO(2)


@pytest.mark.parametrize(
    ("theta", "expected"),
    [
        (3 * math.pi / 2, -math.pi / 2),
        (-math.pi, math.pi),
        (math.pi, math.pi),
        (math.radians(359.0), math.radians(-1.0)),
        (0.0, 0.0),
        (2 * math.pi, 0.0),
        (-3 * math.pi, math.pi),
        (5 * math.pi, math.pi),
        (-math.pi / 2, -math.pi / 2),
        (-math.pi + 1e-12, -math.pi + 1e-12),
    ],
)
def test_wrap_angle_hand_cases(theta, expected):
    torch.testing.assert_close(so2.wrap_angle(t(theta)), t(expected), rtol=0, atol=1e-12)


@pytest.mark.parametrize("base", [math.pi, -math.pi, 3 * math.pi, -7 * math.pi, 1e6 * math.pi])
def test_wrap_angle_range_at_float_edges(base):
    # e.g. nextafter(-pi, 0) naively wraps to just above pi
    for x in [base, *(np.nextafter(base, d) for d in (np.inf, -np.inf))]:
        w = so2.wrap_angle(t(float(x))).item()
        assert -math.pi < w <= math.pi
        assert abs(math.remainder(x - w, 2 * math.pi)) < 1e-9


@PROP
@given(angles)
def test_wrap_angle_properties(theta):
    w = so2.wrap_angle(theta)
    assert bool(((w > -math.pi) & (w <= math.pi)).all())
    turns = (theta - w) / (2 * math.pi)
    torch.testing.assert_close(turns, turns.round(), rtol=0, atol=1e-12)
    x = theta.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(so2.wrap_angle(x).sum(), x)
    torch.testing.assert_close(g, torch.ones_like(g))


@PROP
@given(angles, angles)
def test_so2_exp_log_and_group_laws(a, b):
    Ra, Rb = so2.exp(a), so2.exp(b)
    torch.testing.assert_close(Ra, torch.linalg.matrix_exp(so2.hat(a)), rtol=0, atol=1e-9)
    torch.testing.assert_close(so2.vee(so2.hat(a)), a, rtol=0, atol=0)
    torch.testing.assert_close(so2.log(Ra), so2.wrap_angle(a), rtol=0, atol=TOL)
    torch.testing.assert_close(so2.exp(so2.log(Ra)), Ra, rtol=0, atol=TOL)
    torch.testing.assert_close(so2.compose(Ra, Rb), so2.exp(a + b), rtol=0, atol=TOL)
    eye = torch.eye(2, dtype=D).expand_as(Ra)
    torch.testing.assert_close(so2.compose(Ra, so2.inverse(Ra)), eye, rtol=0, atol=TOL)


def test_so2_log_range_at_pi():
    # atan2(-0.0, -1) = -pi; log must still return +pi
    R = torch.tensor([[-1.0, 0.0], [-0.0, -1.0]], dtype=D)
    assert so2.log(R).item() == math.pi


# ---------------------------------------------------------------- SE(2)


@PROP
@given(any_xi)
def test_se2_exp_matches_matrix_exponential_and_hat_vee(xi):
    torch.testing.assert_close(se2.vee(se2.hat(xi)), xi, rtol=0, atol=0)
    torch.testing.assert_close(se2.exp(xi), torch.linalg.matrix_exp(se2.hat(xi)), rtol=0, atol=1e-9)


@PROP
@given(small_xi)
def test_se2_log_of_exp_below_pi(xi):
    torch.testing.assert_close(se2.log(se2.exp(xi)), xi, rtol=0, atol=TOL)


@PROP
@given(any_xi, any_xi, any_xi)
def test_se2_group_laws_and_round_trips(a, b, c):
    A, B, C = se2.exp(a), se2.exp(b), se2.exp(c)
    torch.testing.assert_close(se2.exp(se2.log(A)), A, rtol=0, atol=TOL)
    eye = torch.eye(3, dtype=D).expand_as(A)
    torch.testing.assert_close(se2.compose(A, se2.inverse(A)), eye, rtol=0, atol=TOL)
    torch.testing.assert_close(se2.compose(se2.inverse(A), A), eye, rtol=0, atol=TOL)
    torch.testing.assert_close(
        se2.compose(se2.compose(A, B), C), se2.compose(A, se2.compose(B, C)), rtol=0, atol=TOL
    )
    delta = se2.log(se2.inverse(A) @ B)
    out = A @ se2.exp(delta)
    torch.testing.assert_close(out, B.expand_as(out), rtol=0, atol=TOL)


@PROP
@given(any_xi, any_xi)
def test_se2_adjoint_and_act(a, xi):
    T = se2.exp(a)
    ad_xi = (se2.adjoint(T) @ xi[..., None])[..., 0]
    torch.testing.assert_close(se2.exp(ad_xi), T @ se2.exp(xi) @ se2.inverse(T), rtol=0, atol=TOL)
    p = xi[..., :2]
    ph = torch.cat([p, torch.ones_like(p[..., :1])], dim=-1)
    torch.testing.assert_close(se2.act(T, p), (T @ ph[..., None])[..., :2, 0], rtol=0, atol=TOL)


def _pose(x: float, y: float, th: float) -> torch.Tensor:
    c, s = math.cos(th), math.sin(th)
    return torch.tensor([[c, -s, x], [s, c, y], [0, 0, 1]], dtype=D)


@pytest.mark.parametrize("omega", [0.0, 1e-12, 1e-9, 1e-4, 0.9, -2.0, 25.0])
def test_se2_exp_is_exact_differential_drive_step(omega):
    x, y, th, v, tau = 0.3, -1.2, 2.9, 1.7, 0.1
    T1 = _pose(x, y, th) @ se2.exp(tau * torch.tensor([v, 0.0, omega], dtype=D))
    half = t(omega * tau / 2)
    sinc = torch.sinc(half / math.pi)  # torch.sinc(z) = sin(pi z) / (pi z)
    expected = torch.stack(
        [
            x + v * tau * sinc * torch.cos(th + half),
            y + v * tau * sinc * torch.sin(th + half),
        ]
    )
    torch.testing.assert_close(T1[:2, 2], expected, rtol=0, atol=1e-14)
    torch.testing.assert_close(
        so2.log(T1[:2, :2]), so2.wrap_angle(t(th + omega * tau)), rtol=0, atol=1e-13
    )


@pytest.mark.parametrize("omega", [0.0, 1e-9, math.pi - 1e-6])
def test_se2_finite_values_and_gradients_near_singularities(omega):
    xi = torch.tensor([0.4, -0.3, omega], dtype=D, requires_grad=True)
    T = se2.exp(xi)
    (g,) = torch.autograd.grad(T.sum(), xi)
    assert torch.isfinite(T).all() and torch.isfinite(g).all()
    T = T.detach().requires_grad_(True)
    out = se2.log(T)
    (g,) = torch.autograd.grad(out.sum(), T)
    assert torch.isfinite(out).all() and torch.isfinite(g).all()
    torch.testing.assert_close(out, xi.detach(), rtol=0, atol=1e-12)
