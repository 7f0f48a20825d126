"""Standard errors: the exact Fisher information of an i.i.d. Gaussian σ, the Hessian
against finite differences of the gradient, and a value the data cannot identify."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import camera_data, camera_filter

from torchekf.filter import ExtendedKalmanFilter
from torchekf.fisher import format_errors, innovation_nll, nll_hessian, standard_errors
from torchekf.models import ConstantVelocity, LinearObservation
from torchekf.noise import DiagonalCovariance


def static_problem(batch=8, steps=25, dead_sensor=False):
    """A state known exactly (P₀, Q ≈ 0) measured with z ~ N(0, σ²): the NLL of σ is that
    of N = B·T i.i.d. draws per axis. σ is set to its MLE √(Σz²/N)."""
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(batch, steps, 1, 2, generator=gen) * torch.tensor([0.3, 0.7])
    mle = z.pow(2).mean((0, 1, 2)).sqrt()
    sensors = {"pos": LinearObservation([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])}
    noise = {"pos": DiagonalCovariance(mle, min_std=0.0)}
    data = {
        "controls": torch.zeros(batch, steps, 1),
        "meas_pos": z,
        "mask_pos": torch.ones(batch, steps, 1, dtype=torch.bool),
        "initial_mean": torch.zeros(batch, 4),
        "initial_cov": 1e-20 * torch.eye(4).expand(batch, 4, 4),
        "dt": torch.tensor(0.1),
    }
    if dead_sensor:  # a sensor that never measures: its σ cannot be learned from these data
        sensors["dead"] = LinearObservation([[0.0, 0.0, 1.0, 0.0]])
        noise["dead"] = DiagonalCovariance([0.5])
        data["meas_dead"] = torch.full((batch, steps, 1, 1), float("nan"))
        data["mask_dead"] = torch.zeros(batch, steps, 1, dtype=torch.bool)
    ekf = ExtendedKalmanFilter(
        ConstantVelocity(num_axes=2),
        DiagonalCovariance([1e-12] * 4, learnable=False, min_std=0.0),
        sensors,
        noise,
    )
    return ekf, data, mle, batch * steps


def test_iid_sigma_has_the_textbook_standard_error():
    ekf, data, mle, n = static_problem()
    se = standard_errors(ekf, data, chunk=3)
    for axis, name in enumerate(("x", "y")):
        key = f"R.pos.std[{name}]" if f"R.pos.std[{name}]" in se.values else f"R.pos.std[{axis}]"
        assert se.values[key] == pytest.approx(mle[axis].item(), rel=1e-12)
        # d²/ds² [N s + Σz² e^{-2s}/2] = 2N at the MLE, s = log σ: SE(σ) = σ/√(2N).
        assert se.errors[key] == pytest.approx(mle[axis].item() / math.sqrt(2 * n), rel=1e-6)
    assert se.converged and all(se.identifiable.values())
    assert se.eigenvalues.tolist() == pytest.approx([2 * n, 2 * n], rel=1e-6)


def test_hessian_matches_finite_differences_of_the_gradient():
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=6)
    hess, names = nll_hessian(ekf, data, chunk=1)
    params = [p for p in ekf.parameters() if p.requires_grad]
    assert len(names) == sum(p.numel() for p in params) == hess.shape[0] == 10

    def grad():
        ekf.zero_grad()
        innovation_nll(ekf, data).backward()
        return torch.cat([p.grad.reshape(-1) for p in params])

    eps, cols = 1e-6, []
    with torch.no_grad():
        flat = [(p, i) for p in params for i in range(p.numel())]
    for p, i in flat:
        with torch.no_grad():
            p.view(-1)[i] += eps
        plus = grad()
        with torch.no_grad():
            p.view(-1)[i] -= 2 * eps
        minus = grad()
        with torch.no_grad():
            p.view(-1)[i] += eps
        cols.append((plus - minus) / (2 * eps))
    fd = torch.stack(cols, 1)
    torch.testing.assert_close(hess, 0.5 * (fd + fd.T), rtol=1e-5, atol=1e-4 * fd.abs().max())


@pytest.mark.parametrize("rows_per_pass", [3, 10, 64])
def test_rows_per_pass_gives_the_same_hessian(rows_per_pass):
    # Batched one-hot back-propagations (k rows per pass, the last pass shorter when k
    # does not divide the rows) against one row per pass; with `active`, the block of
    # active rows and columns is unchanged and the inactive block stays 0.
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=6)
    one, _ = nll_hessian(ekf, data)
    many, _ = nll_hessian(ekf, data, rows_per_pass=rows_per_pass)
    torch.testing.assert_close(many, one, rtol=1e-12, atol=1e-12 * one.abs().max())
    active = torch.tensor([i % 3 != 1 for i in range(10)])
    part, _ = nll_hessian(ekf, data, active=active, rows_per_pass=rows_per_pass)
    both, neither = active[:, None] & active[None, :], ~active[:, None] & ~active[None, :]
    torch.testing.assert_close(part[both], one[both], rtol=1e-12, atol=1e-12 * one.abs().max())
    assert (part[neither] == 0).all()


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_rows_per_pass_must_be_a_positive_integer(bad):
    ekf = camera_filter()
    data = camera_data(ekf, batch=1, steps=2)
    with pytest.raises(ValueError, match="rows_per_pass must be an integer ≥ 1"):
        nll_hessian(ekf, data, rows_per_pass=bad)


def test_a_sensor_that_never_measures_is_flagged():
    ekf, data, mle, n = static_problem(dead_sensor=True)
    se = standard_errors(ekf, data)
    dead = [k for k in se.values if k.startswith("R.dead.")]
    assert dead and all(not se.identifiable[k] and se.errors[k] == math.inf for k in dead)
    live = [k for k in se.values if k.startswith("R.pos.")]
    assert all(se.identifiable[k] for k in live)
    assert se.errors[live[0]] == pytest.approx(mle[0].item() / math.sqrt(2 * n), rel=1e-6)
    text = format_errors(se)
    assert "NOT IDENTIFIABLE" in text and "near-singular" in text


def test_fixed_entries_are_left_out_not_flagged():
    ekf, data, mle, n = static_problem()
    ekf.measurement_noise["pos"] = DiagonalCovariance(mle, min_std=0.0, fixed=[1])
    se = standard_errors(ekf, data)
    fixed = [k for k in se.values if k.endswith("(fixed)")]
    assert len(fixed) == 1 and se.errors[fixed[0]] == 0.0
    assert len(se.raw_names) == 1 and se.converged and math.isfinite(se.condition)
    (free,) = [k for k in se.values if k.startswith("R.pos.") and k not in fixed]
    assert se.errors[free] == pytest.approx(mle[0].item() / math.sqrt(2 * n), rel=1e-6)
    assert "not learned" in format_errors(se)
