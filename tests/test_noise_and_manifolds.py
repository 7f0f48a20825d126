"""Covariance modules (PD by construction, values, errors) and the vector space maps."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.noise import DiagonalCovariance, FullCovariance, covariance_from_spec


def test_diagonal_covariance_values_and_gradients():
    cov = DiagonalCovariance([0.1, 2.0, 3.0], min_std=1e-3)
    torch.testing.assert_close(cov.std(), torch.tensor([0.1, 2.0, 3.0]))
    torch.testing.assert_close(cov.matrix(), torch.diag(torch.tensor([0.01, 4.0, 9.0])))
    cov.matrix().trace().backward()
    # d(σ²)/ds = 2σ·(σ − σ_min)
    torch.testing.assert_close(
        cov.log_std.grad, 2 * torch.tensor([0.1, 2.0, 3.0]) * (torch.tensor([0.1, 2.0, 3.0]) - 1e-3)
    )
    with torch.no_grad():
        cov.log_std.fill_(-1e3)  # the floor keeps it positive definite
    assert (torch.linalg.eigvalsh(cov.matrix()) >= 1e-6 - 1e-18).all()


def test_full_covariance_round_trip_and_pd_by_construction():
    a = torch.tensor([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 0.5]])
    cov = FullCovariance(a)
    torch.testing.assert_close(cov.matrix(), a)
    torch.testing.assert_close(cov.std(), a.diagonal().sqrt())
    with torch.no_grad():
        cov.unit_lower.normal_()
        cov.log_diag.normal_()
    assert (torch.linalg.eigvalsh(cov.matrix()) > 0).all()
    fixed = FullCovariance(a, learnable=False)
    assert list(fixed.parameters()) == []


def test_covariance_errors_name_the_problem():
    with pytest.raises(ValueError, match="std must be > min_std"):
        DiagonalCovariance([1.0, -1.0])
    with pytest.raises(ValueError, match=r"std must have shape \(dim,\)"):
        DiagonalCovariance([[1.0]])
    with pytest.raises(
        ValueError, match="must be positive definite, its smallest eigenvalue is -1"
    ):
        FullCovariance([[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ValueError, match="must be symmetric"):
        FullCovariance([[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="std must be finite"):
        DiagonalCovariance([1.0, math.nan])
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['sigma'\] in Q"):
        covariance_from_spec({"sigma": [1.0]}, 1, "Q")
    with pytest.raises(ValueError, match="Q has dimension 2, expected 3"):
        covariance_from_spec({"std": [1.0, 1.0]}, 3, "Q")


def test_covariance_from_spec_kinds():
    assert isinstance(covariance_from_spec({"std": [1.0, 2.0]}, 2, "R"), DiagonalCovariance)
    full = covariance_from_spec({"matrix": [[1.0, 0.1], [0.1, 1.0]], "learnable": False}, 2, "R")
    assert isinstance(full, FullCovariance) and not full.learnable
    exported = {"type": "diagonal", "std": [1.0, 2.0], "matrix": [[1.0, 0.0], [0.0, 4.0]]}
    torch.testing.assert_close(
        covariance_from_spec(exported, 2, "R").std(), torch.tensor([1.0, 2.0])
    )


def test_wrap_angle_cases():
    cases = {
        3 * math.pi / 2: -math.pi / 2,
        -math.pi: math.pi,
        math.pi: math.pi,
        math.radians(359.0): math.radians(-1.0),
        0.0: 0.0,
        7 * math.pi: math.pi,
    }
    for a, expected in cases.items():
        assert wrap_angle(torch.tensor(a)).item() == pytest.approx(expected, abs=1e-12)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
)
def test_vector_space_retract_local_round_trip(x, y):
    space = VectorSpace(3, angle_indices=(2,))
    x = space.retract(torch.zeros(3), torch.tensor(x))
    y = space.retract(torch.zeros(3), torch.tensor(y))
    delta = space.local(x, y)
    assert -math.pi < delta[2] <= math.pi
    torch.testing.assert_close(space.retract(x, delta), y, rtol=0, atol=1e-10)


@pytest.mark.parametrize("angles", [(), (2,), (0, 3), (0, 1, 2, 3)])
def test_vector_space_wraps_its_angles_only(angles):
    space = VectorSpace(4, angle_indices=angles)
    v = torch.linspace(-20.0, 20.0, 2 * 5 * 4, dtype=torch.float64).reshape(2, 5, 4)
    v.requires_grad_(True)
    expected = torch.stack(
        [wrap_angle(v[..., i]) if i in angles else v[..., i] for i in range(4)], -1
    )
    out = space.retract(v, torch.zeros_like(v))
    assert torch.equal(out, expected)
    assert torch.equal(space.local(torch.zeros_like(v), v), expected)
    # The wrap's derivative is 1 on every component (angles included).
    (grad,) = torch.autograd.grad(out.sum(), v)
    assert torch.equal(grad, torch.ones_like(v))
    compiled = torch.compile(space.retract, fullgraph=True, dynamic=False)
    assert torch.equal(compiled(v.detach(), torch.zeros_like(v)), expected.detach())


def test_vector_space_errors():
    with pytest.raises(ValueError, match="angle_indices entry 3 is outside"):
        VectorSpace(3, (3,))
    with pytest.raises(ValueError, match="dim must be a positive integer"):
        VectorSpace(0)


def test_fixed_entries_keep_their_value_and_get_no_gradient():
    cov = DiagonalCovariance([0.1, 2.0, 3.0, 0.5], fixed=[3, 1])
    assert cov.fixed == (1, 3)
    torch.testing.assert_close(cov.std(), torch.tensor([0.1, 2.0, 3.0, 0.5]))
    cov.matrix().trace().backward()
    grad = cov.log_std.grad
    assert grad[1] == 0 and grad[3] == 0
    torch.testing.assert_close(
        grad[[0, 2]], 2 * torch.tensor([0.1, 3.0]) * torch.tensor([0.1, 3.0])
    )
    with torch.no_grad():
        cov.log_std.fill_(0.0)  # an optimiser step on every entry
    torch.testing.assert_close(
        cov.std(), torch.tensor([1.0, 2.0, 1.0, 0.5]) + torch.tensor([1e-9, 0, 1e-9, 0])
    )
    spec = cov.spec()
    assert spec["fixed"] == [1, 3]
    again = covariance_from_spec(spec, 4, "Q")
    torch.testing.assert_close(again.std(), cov.std())
    assert again.fixed == (1, 3)
    with pytest.raises(ValueError, match=r"Q: fixed must hold distinct indices in \[0, 4\)"):
        covariance_from_spec({"std": [1.0] * 4, "fixed": [4]}, 4, "Q")
    with pytest.raises(ValueError, match="fixed must hold distinct indices"):
        DiagonalCovariance([1.0, 1.0], fixed=[0, 0])
    with pytest.raises(ValueError, match="fixed must be a list of integer indices"):
        DiagonalCovariance([1.0, 1.0], fixed=[1.7])
    # A state dict saved before `fixed` existed (no mask buffers) still loads.
    old = {"log_std": torch.log(torch.tensor([0.5, 0.25]) - 1e-9)}
    loaded = DiagonalCovariance([1.0, 1.0])
    loaded.load_state_dict(old)
    torch.testing.assert_close(loaded.std(), torch.tensor([0.5, 0.25]))
    with pytest.raises(ValueError, match="Q.fixed is supported by type 'diagonal' only"):
        covariance_from_spec({"matrix": [[1.0]], "fixed": [0]}, 1, "Q")


def test_full_covariance_off_diagonal_parameters_are_scale_free():
    """N = L_ij / L_ii does not change when the variables change units (Σ → D Σ D)."""
    a = torch.tensor([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 0.5]])
    d = torch.diag(torch.tensor([1e-3, 10.0, 0.2]))
    base, scaled = FullCovariance(a), FullCovariance(d @ a @ d)
    torch.testing.assert_close(scaled.unit_lower, base.unit_lower, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(scaled.matrix(), d @ a @ d, rtol=1e-12, atol=1e-18)
    L = torch.linalg.cholesky(a)
    torch.testing.assert_close(base.unit_lower, torch.tril(L / L.diagonal()[:, None], -1))
