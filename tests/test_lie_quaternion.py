"""Tests for torchekf.lie.quaternion (wxyz, float64), incl. pytorch_kinematics conventions."""

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import pytorch_kinematics.transforms as pkt
import torch
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays

from torchekf.lie import quaternion as quat
from torchekf.lie import so3

D = torch.float64
BATCH_SHAPES = [(), (1,), (3, 2)]
PROP = settings(max_examples=50, deadline=None)
TOL = 1e-10


def tensors(dim: int, bound: float) -> st.SearchStrategy[torch.Tensor]:
    return st.sampled_from(BATCH_SHAPES).flatmap(
        lambda b: arrays(np.float64, (*b, dim), elements=st.floats(-bound, bound)).map(
            torch.from_numpy
        )
    )


rotvecs = tensors(3, 4.0)
small_vec = tensors(3, 1.8)  # |u| < pi
# raw 4-vectors away from 0 so that they can be normalised (any sign of w, any angle)
raw_quats = tensors(4, 1.0).filter(lambda q: bool((q.norm(dim=-1) > 1e-3).all()))
unit_quats = raw_quats.map(quat.normalize)


def unit(*v: float) -> torch.Tensor:
    a = torch.tensor(v, dtype=D)
    return a / a.norm()


AXES = [unit(1, 0, 0), unit(0, 1, 0), unit(0, 0, 1), unit(1, 2, -0.5), unit(-1, 1, 1)]
IDENTITY = torch.tensor([1.0, 0, 0, 0], dtype=D)


def same_rotation(q: torch.Tensor, p: torch.Tensor, atol: float = TOL) -> None:
    """q and p are equal up to the sign ambiguity q ~ -q."""
    dot = (q * p).sum(-1).abs()
    torch.testing.assert_close(dot, torch.ones_like(dot), rtol=0, atol=atol)


# ---------------------------------------------------------------- conventions


def test_order_is_wxyz_hand_case():
    c = math.cos(math.pi / 4)
    q = torch.tensor([c, 0.0, 0.0, c], dtype=D)  # 90 deg about z
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=D)
    torch.testing.assert_close(quat.to_rotation_matrix(q), Rz, rtol=0, atol=1e-15)
    torch.testing.assert_close(quat.from_rotation_matrix(Rz), q, rtol=0, atol=1e-15)
    torch.testing.assert_close(quat.exp(torch.tensor([0, 0, math.pi / 4], dtype=D)), q)
    torch.testing.assert_close(
        quat.rotate(q, torch.tensor([1.0, 0, 0], dtype=D)), torch.tensor([0, 1.0, 0], dtype=D)
    )
    # Hamilton product: i j = k
    i, j, k = torch.eye(4, dtype=D)[1:]
    torch.testing.assert_close(quat.multiply(i, j), k, rtol=0, atol=0)
    torch.testing.assert_close(quat.multiply(j, i), -k, rtol=0, atol=0)


@PROP
@given(raw_quats, raw_quats)
def test_agrees_with_pytorch_kinematics(q, p):
    torch.testing.assert_close(quat.multiply(q, p), pkt.quaternion_raw_multiply(q, p))
    qn = quat.normalize(q)
    R = quat.to_rotation_matrix(qn)
    same_rotation(quat.from_rotation_matrix(R), pkt.matrix_to_quaternion(R))
    v = p[..., 1:]
    torch.testing.assert_close(quat.rotate(qn, v), pkt.quaternion_apply(qn, v), rtol=0, atol=TOL)


# ---------------------------------------------------------------- algebra


@PROP
@given(unit_quats, unit_quats)
def test_multiply_matches_matrix_product(q, p):
    Rq, Rp = quat.to_rotation_matrix(q), quat.to_rotation_matrix(p)
    torch.testing.assert_close(
        quat.to_rotation_matrix(quat.multiply(q, p)), Rq @ Rp, rtol=0, atol=TOL
    )


@PROP
@given(raw_quats, raw_quats, raw_quats)
def test_associativity_inverse_conjugate_normalize(a, b, c):
    left = quat.multiply(quat.multiply(a, b), c)
    torch.testing.assert_close(left, quat.multiply(a, quat.multiply(b, c)), rtol=0, atol=TOL)
    ident = IDENTITY.expand_as(a)
    torch.testing.assert_close(quat.multiply(a, quat.inverse(a)), ident, rtol=0, atol=TOL)
    torch.testing.assert_close(quat.multiply(quat.inverse(a), a), ident, rtol=0, atol=TOL)
    n = quat.normalize(a)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(a.shape[:-1], dtype=D))
    torch.testing.assert_close(quat.inverse(n), quat.conjugate(n), rtol=0, atol=TOL)
    torch.testing.assert_close(quat.conjugate(quat.conjugate(a)), a, rtol=0, atol=0)


@PROP
@given(unit_quats, tensors(3, 5.0))
def test_rotate_is_sandwich_product(q, p):
    pure = torch.cat([torch.zeros_like(p[..., :1]), p], dim=-1)
    sandwich = quat.multiply(quat.multiply(q, pure), quat.conjugate(q))
    out = quat.rotate(q, p)
    torch.testing.assert_close(out, sandwich[..., 1:].expand_as(out), rtol=0, atol=TOL)
    torch.testing.assert_close(
        out, (quat.to_rotation_matrix(q) @ p[..., None])[..., 0].expand_as(out), rtol=0, atol=TOL
    )


# ---------------------------------------------------------------- exp / log / kinematics


@PROP
@given(rotvecs)
def test_exp_of_half_rotation_vector_is_so3_exp(phi):
    torch.testing.assert_close(
        quat.to_rotation_matrix(quat.exp(phi / 2)), so3.exp(phi), rtol=0, atol=TOL
    )


@PROP
@given(small_vec, unit_quats)
def test_exp_log_round_trips(u, q):
    torch.testing.assert_close(quat.log(quat.exp(u)), u, rtol=0, atol=TOL)
    torch.testing.assert_close(quat.exp(quat.log(q)), q, rtol=0, atol=TOL)


def test_log_small_angle_accuracy():
    # both sides of the series switch |u|/w = 1e-2 of log
    for t in [1e-12, 1e-9, 1e-6, 1e-3, 0.0099, 0.0101]:
        u = t * AXES[3]
        torch.testing.assert_close(quat.log(quat.exp(u)), u, rtol=1e-12, atol=1e-20)


def test_log_at_minus_one():
    # q = -1 is exp of any pi-length vector; log must pick one, not return 0
    q = -IDENTITY
    torch.testing.assert_close(quat.exp(quat.log(q)), q, rtol=0, atol=1e-15)
    torch.testing.assert_close(quat.log(q).norm(), torch.tensor(math.pi, dtype=D))


@PROP
@given(unit_quats, tensors(3, 3.0), st.floats(1e-3, 0.5))
def test_quaternion_and_matrix_kinematics_agree(q, omega, tau):
    """q_{k+1} = q_k o exp([0, tau w / 2]) and R_{k+1} = R_k exp(tau w^) are the same rotation."""
    R = quat.to_rotation_matrix(q)
    q_next = quat.multiply(q, quat.exp(tau * omega / 2))
    R_next = R @ so3.exp(tau * omega)
    torch.testing.assert_close(quat.to_rotation_matrix(q_next), R_next, rtol=0, atol=TOL)
    torch.testing.assert_close(q_next.norm(dim=-1), torch.ones(q_next.shape[:-1], dtype=D))


@pytest.mark.parametrize("t", [0.0, 1e-9, 1e-5, math.pi / 2, math.pi - 1e-6])
def test_exp_log_finite_gradients(t):
    u = (t * AXES[3]).requires_grad_(True)
    q = quat.exp(u)
    (g,) = torch.autograd.grad((q * torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=D)).sum(), u)
    assert torch.isfinite(q).all() and torch.isfinite(g).all()
    q = q.detach().requires_grad_(True)
    v = quat.log(q)
    (g,) = torch.autograd.grad(v.sum(), q)
    assert torch.isfinite(v).all() and torch.isfinite(g).all()
    torch.testing.assert_close(v, u.detach(), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- matrix conversions


@PROP
@given(rotvecs)
def test_matrix_round_trip(phi):
    R = so3.exp(phi)
    q = quat.from_rotation_matrix(R)
    assert bool((q[..., 0] >= 0).all())
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(phi.shape[:-1], dtype=D))
    torch.testing.assert_close(quat.to_rotation_matrix(q), R, rtol=0, atol=TOL)
    same_rotation(q, quat.exp(phi / 2))


@pytest.mark.parametrize("axis", AXES)
@pytest.mark.parametrize("offset", [0.0, 1e-9, 1e-6, -1e-6, math.pi])  # pi: the identity
def test_matrix_round_trip_near_180_degrees(axis, offset):
    theta = math.pi - offset
    R = so3.exp(theta * axis).requires_grad_(True)
    q = quat.from_rotation_matrix(R)
    torch.testing.assert_close(quat.to_rotation_matrix(q), R, rtol=0, atol=1e-12)
    same_rotation(q, quat.exp(theta * axis / 2), atol=1e-12)
    (g,) = torch.autograd.grad((q * torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=D)).sum(), R)
    assert torch.isfinite(g).all()  # pytorch_kinematics' matrix_to_quaternion is NaN at I
