"""torchekf.optim: L-BFGS with the approximate Wolfe line search, against torch's
strong-Wolfe L-BFGS (identical where it is asked for), exact minimisers, a loss whose
values carry round-off noise, and the line search's own conditions."""

from __future__ import annotations

import math

import pytest
import torch

import torchekf.optim as optim
from torchekf.errors import FilterDivergenceError
from torchekf.optim import (
    LBFGS,
    LinePoint,
    _cubic_minimiser,
    _secant_root,
    approximate_wolfe_search,
)


def rosenbrock(x: torch.Tensor) -> torch.Tensor:
    return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2


def fit(loss_fn, x0, steps=1, **options):
    x = x0.clone().requires_grad_(True)
    opt = LBFGS([x], **options)

    def closure():
        opt.zero_grad()
        value = loss_fn(x)
        value.backward()
        return value

    for _ in range(steps):
        opt.step(closure)
    return x.detach(), opt


def test_strong_wolfe_is_torchs_lbfgs_bit_for_bit():
    x0 = torch.tensor([-1.2, 1.0], dtype=torch.float64)
    options = dict(max_iter=15, line_search_fn="strong_wolfe", history_size=5)
    ours, _ = fit(rosenbrock, x0, steps=3, **options)
    x = x0.clone().requires_grad_(True)
    ref = torch.optim.LBFGS([x], **options)

    def closure():
        ref.zero_grad()
        value = rosenbrock(x)
        value.backward()
        return value

    for _ in range(3):
        ref.step(closure)
    assert not torch.equal(ours, x0)
    assert torch.equal(ours, x.detach())


@pytest.mark.parametrize("line_search", ["strong_wolfe", "approximate_wolfe"])
def test_rosenbrock_minimum(line_search):
    x, opt = fit(
        rosenbrock,
        torch.tensor([-1.2, 1.0], dtype=torch.float64),
        max_iter=200,
        line_search_fn=line_search,
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )
    assert x.tolist() == pytest.approx([1.0, 1.0], abs=1e-7)
    assert opt.state[opt._params[0]]["func_evals"] < 100


def test_quadratic_minimiser_exact():
    """0.5 xᵀAx − bᵀx with A SPD (condition 1e3): L-BFGS reaches A⁻¹b to round-off."""
    gen = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(8, 8, generator=gen, dtype=torch.float64))
    a = q @ torch.diag(torch.logspace(0, 3, 8, dtype=torch.float64)) @ q.T
    b = torch.randn(8, generator=gen, dtype=torch.float64)
    x, _ = fit(
        lambda x: 0.5 * x @ a @ x - b @ x,
        torch.zeros(8, dtype=torch.float64),
        steps=3,
        max_iter=50,
        line_search_fn="approximate_wolfe",
        tolerance_grad=1e-13,
        tolerance_change=1e-16,
    )
    assert torch.allclose(x, torch.linalg.solve(a, b), rtol=0, atol=1e-9)


def noisy_quadratic(x: torch.Tensor) -> torch.Tensor:
    """1000 + ½ xᵀ diag(1 … 100) x with the exact gradient and a value off by up to
    3e-4 (3e-7 relative — the float32 filter likelihood's round-off), a deterministic
    function of x."""
    scale = torch.logspace(0, 2, x.numel(), dtype=x.dtype)
    noise = 3e-4 * torch.sin(1e7 * x.detach().sum())
    return 1000 + 0.5 * (scale * x * x).sum() + noise


@pytest.mark.parametrize("line_search", ["strong_wolfe", "approximate_wolfe"])
def test_round_off_in_the_loss(line_search):
    """Strong Wolfe compares loss values and stalls once the decreases sink into the
    noise (measured: max |g| = 9.6e-4 from the 2nd step on); the approximate Wolfe search
    goes on to 1.5e-7."""
    x, _ = fit(
        noisy_quadratic,
        torch.ones(10, dtype=torch.float64),
        steps=8,
        max_iter=20,
        history_size=20,
        line_search_fn=line_search,
        tolerance_grad=1e-10,
        tolerance_change=1e-14,
    )
    grad = torch.logspace(0, 2, 10, dtype=torch.float64) * x
    if line_search == "strong_wolfe":
        assert grad.abs().max() > 3e-4
    else:
        assert grad.abs().max() < 1e-6


def line(phi, dphi):
    def evaluate(t):
        return LinePoint(t, phi(t), torch.zeros(1), dphi(t))

    return evaluate


@pytest.mark.parametrize("t0", [1e-3, 0.5, 3.0, 40.0])
def test_search_meets_its_conditions(t0):
    """φ(t) = (t − 2)² (minimum at 2), from any first step: the accepted step meets the
    Wolfe conditions with δ = 0.1, σ = 0.9."""
    evaluate = line(lambda t: (t - 2) ** 2, lambda t: 2 * (t - 2))
    start = evaluate(0.0)
    found, evals = approximate_wolfe_search(evaluate, start, t0)
    assert found.slope >= 0.9 * start.slope
    assert found.loss <= start.loss + 0.1 * found.t * start.slope
    assert 1 <= evals <= 10


def test_search_accepts_a_rise_within_epsilon():
    """Exact slopes φ'(t) = 1e-3 (t − 1) but loss values that rise by 1e-7 relative (as
    round-off would): t = 1 fails the Wolfe test, passes within ε = 1e-6 relative; with
    ε = 0 no step passes and the search stays at the start."""
    evaluate = line(lambda t: 10.0 + 1e-6 * t * t, lambda t: (t - 1) * 1e-3)
    start = evaluate(0.0)
    found, evals = approximate_wolfe_search(evaluate, start, 1.0)
    assert found.t == 1.0 and evals == 1
    strict, _ = approximate_wolfe_search(evaluate, start, 1.0, epsilon=0.0, max_evals=8)
    assert strict is start


def test_search_without_an_acceptable_step_stays_put():
    """A direction along which the loss only rises (a wrong slope): after max_evals the
    search returns the start, t = 0."""
    evaluate = line(lambda t: 1.0 + t, lambda t: 1.0)
    start = LinePoint(0.0, 1.0, torch.zeros(1), -1.0)
    found, evals = approximate_wolfe_search(evaluate, start, 1.0, max_evals=6)
    assert found is start and evals <= 6


def test_interpolants_are_exact():
    """The cubic through two points of a cubic is that cubic, and the slopes' secant of a
    quadratic is exact: both give the true minimiser."""
    cubic = (lambda t: (t - 1) ** 3 - 3 * (t - 1), lambda t: 3 * (t - 1) ** 2 - 3)
    a, b = (LinePoint(t, cubic[0](t), torch.zeros(1), cubic[1](t)) for t in (0.5, 3.0))
    assert _cubic_minimiser(a, b) == pytest.approx(2.0, abs=1e-12)
    a, b = (LinePoint(t, (t - 3) ** 2, torch.zeros(1), 2 * (t - 3)) for t in (0.0, 5.0))
    assert _secant_root(a, b) == pytest.approx(3.0, abs=1e-12)
    assert _cubic_minimiser(a, b) == pytest.approx(3.0, abs=1e-12)
    flat = LinePoint(1.0, 0.0, torch.zeros(1), 1.0)
    assert _secant_root(flat, LinePoint(2.0, 1.0, torch.zeros(1), 1.0)) is None


def test_checkpoint_resume_continues_the_same_iterates():
    """state_dict after one step, loaded into a fresh optimiser: the second step is the
    same as without the interruption."""
    x0 = torch.tensor([-1.2, 1.0], dtype=torch.float64)
    options = dict(max_iter=4, line_search_fn="approximate_wolfe")
    straight, _ = fit(rosenbrock, x0, steps=2, **options)
    first, opt = fit(rosenbrock, x0, steps=1, **options)
    saved = opt.state_dict()
    x = first.clone().requires_grad_(True)
    fresh = LBFGS([x], **options)
    fresh.load_state_dict(saved)

    def closure():
        fresh.zero_grad()
        value = rosenbrock(x)
        value.backward()
        return value

    fresh.step(closure)
    assert not torch.equal(first, straight)
    assert torch.equal(x.detach(), straight)


def diverging_quadratic(limit: float, calls: list):
    """½ Σ (x − 3)², whose 'filter' diverges (raises) where some x_i > ``limit``; every
    evaluated x is appended to ``calls``."""

    def loss(x):
        calls.append(x.detach().clone())
        if bool((x > limit).any()):
            raise FilterDivergenceError("the predicted covariance P", [0], 1, False)
        return 0.5 * ((x - 3.0) ** 2).sum()

    return loss


@pytest.mark.parametrize("search", ["approximate_wolfe", "strong_wolfe"])
def test_a_diverged_trial_shrinks_the_step(search):
    """The first trial step (t = min(1, 1/‖g‖₁)·lr = 10/6 along −g = (3, 3): x = 5, in
    either search) lies where the filter diverges: either search treats it as φ = +∞,
    shrinks the step and reaches the minimum x = 3, which lies inside the region that
    evaluates; the parameters never stay at a diverged point."""
    calls = []
    x, opt = fit(
        diverging_quadratic(3.5, calls),
        torch.zeros(2, dtype=torch.float64),
        max_iter=20,
        lr=10.0,
        line_search_fn=search,
    )
    assert x.tolist() == pytest.approx([3.0, 3.0], abs=1e-9)
    diverged = sum(bool((c > 3.5).any()) for c in calls)
    assert diverged >= 1
    assert bool((calls[1] > 3.5).any())  # calls[0]: the start
    assert opt.state[opt._params[0]]["diverged_trials"] == diverged


def walled_quadratic(limit: float, calls: list):
    """:func:`diverging_quadratic` whose 'filter' returns the wall instead of raising: a
    loss of +∞ (with zero gradients), as the training module's all-reduced loss is on
    every rank where any rank diverged."""

    def loss(x):
        calls.append(x.detach().clone())
        if bool((x > limit).any()):
            return (x * 0.0).sum() + math.inf
        return 0.5 * ((x - 3.0) ** 2).sum()

    return loss


@pytest.mark.parametrize("search", ["approximate_wolfe", "strong_wolfe"])
def test_a_returned_wall_is_a_diverged_trial_too(search, monkeypatch):
    """Under several processes a trial's loss of +∞ (the training module's wall) steps
    back exactly as a raised divergence does in one process: the same trials, the same
    iterates bit for bit, the same count."""
    options = dict(max_iter=20, lr=10.0, line_search_fn=search)
    raised, walled = [], []
    x_raised, opt_raised = fit(
        diverging_quadratic(3.5, raised), torch.zeros(2, dtype=torch.float64), **options
    )
    monkeypatch.setattr(optim, "_several_processes", lambda: True)
    x_walled, opt_walled = fit(
        walled_quadratic(3.5, walled), torch.zeros(2, dtype=torch.float64), **options
    )
    assert torch.equal(x_walled, x_raised)
    assert len(walled) == len(raised) and all(map(torch.equal, walled, raised))
    count = opt_walled.state[opt_walled._params[0]]["diverged_trials"]
    assert count == opt_raised.state[opt_raised._params[0]]["diverged_trials"] >= 1


def test_a_wall_at_the_start_of_a_step_is_an_error():
    """No point to step back to: a ValueError naming the start, in either search (and
    without one)."""
    for search in ("approximate_wolfe", "strong_wolfe", None):
        with pytest.raises(ValueError, match="at the start of an L-BFGS step is inf"):
            fit(walled_quadratic(-1.0, []), torch.zeros(2), line_search_fn=search)


def test_a_diverged_start_or_several_processes_still_raise(monkeypatch):
    """Divergence at the current parameters is the fit's error, not a trial's, and so is
    a step's without a line search; under several processes a trial's divergence raises
    too (the ranks must stay in step)."""
    for search in ("approximate_wolfe", "strong_wolfe"):
        with pytest.raises(FilterDivergenceError):
            fit(diverging_quadratic(-1.0, []), torch.zeros(2), line_search_fn=search)
    with pytest.raises(FilterDivergenceError):  # no line search: no step to go back to
        fit(diverging_quadratic(3.5, []), torch.zeros(2, dtype=torch.float64), lr=10.0)
    monkeypatch.setattr(optim, "_several_processes", lambda: True)
    for search in ("approximate_wolfe", "strong_wolfe"):
        with pytest.raises(FilterDivergenceError):
            fit(
                diverging_quadratic(3.5, []),
                torch.zeros(2, dtype=torch.float64),
                lr=10.0,
                line_search_fn=search,
            )


def test_bad_arguments():
    x = torch.zeros(2, requires_grad=True)
    with pytest.raises(ValueError, match="line_search_fn must be one of .* got 'wolfe'"):
        LBFGS([x], line_search_fn="wolfe")
    with pytest.raises(ValueError, match="epsilon must be >= 0, got -1"):
        LBFGS([x], line_search_fn="approximate_wolfe", epsilon=-1.0)
    with pytest.raises(ValueError, match="must descend"):
        approximate_wolfe_search(line(math.exp, math.exp), LinePoint(0.0, 1.0, x, 1.0), 1.0)
