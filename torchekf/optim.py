"""L-BFGS with a line search that tolerates round-off in the loss.

A full-batch filter likelihood in float32 carries round-off noise of a few 1e-7 of its
value. Near the optimum the decrease a step can make is smaller than that noise, so the
strong-Wolfe line search of ``torch.optim.LBFGS`` — whose sufficient-decrease (Armijo)
test compares loss values,

    φ(t) ≤ φ(0) + c₁ t φ'(0),      φ(t) = L(x + t d),  φ'(t) = ∇L(x + t d)·d,

sees no decrease, returns the step t = 0 and L-BFGS stops at a non-stationary point
while the gradient, far less affected by the round-off, still points downhill. The
*approximate Wolfe* conditions of Hager and Zhang (2005) judge a step by its
directional derivative instead, allowing the loss to rise by at most ε:

    σ φ'(0) ≤ φ'(t) ≤ (2δ − 1) φ'(0)   and   φ(t) ≤ φ(0) + ε,   ε = ε_rel |φ(0)|,

and accept any step that meets these or the (weak) Wolfe conditions
``φ(t) ≤ φ(0) + δ t φ'(0)``, ``φ'(t) ≥ σ φ'(0)``. The defaults δ = 0.1, σ = 0.9 and
ε_rel = 1e-6 are Hager and Zhang's.

A trial step at which the filter diverges — the closure raises
:class:`~torchekf.errors.FilterDivergenceError`, e.g. a float32 update whose
I + GᵀG lost definiteness at parameters far along the direction — is a wall, φ(t) = +∞,
in either line search, instead of ending the fit, and so is a trial whose loss the
closure returns as inf or NaN (under several processes the training module returns +∞
on every rank where any rank's filter diverged, see :class:`LBFGS`). The approximate
Wolfe search shrinks the step toward the last point that descended, as it does for a
loss above its ceiling. torch's strong-Wolfe search brackets
the minimum between the last point it accepted and the wall; its cubic step through a
point with φ = +∞ (and a NaN slope) has no real solution, so it bisects the bracket.

:class:`LBFGS` is ``torch.optim.LBFGS`` with ``line_search_fn="approximate_wolfe"``
added; with ``"strong_wolfe"`` or ``None`` it runs torch's iteration, the same steps
wherever no trial diverges.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchekf.errors import FilterDivergenceError

LINE_SEARCHES = ("strong_wolfe", "approximate_wolfe")


@dataclass
class LinePoint:
    """One evaluation along the search direction: step t, loss φ(t), flat gradient and
    directional derivative φ'(t)."""

    t: float
    loss: float
    grad: torch.Tensor
    slope: float


def _cubic_minimiser(a: LinePoint, b: LinePoint) -> float | None:
    """Minimiser of the cubic through (t, φ, φ') at ``a`` and ``b``; None if that cubic
    has no local minimum.

    With d₁ = φ'(a) + φ'(b) − 3 (φ(a) − φ(b)) / (t_a − t_b) and
    d₂ = sign(t_b − t_a) √(d₁² − φ'(a) φ'(b)), the minimiser is
    t_b − (t_b − t_a) (φ'(b) + d₂ − d₁) / (φ'(b) − φ'(a) + 2 d₂).
    """
    d1 = a.slope + b.slope - 3 * (a.loss - b.loss) / (a.t - b.t)
    disc = d1 * d1 - a.slope * b.slope
    if disc < 0:
        return None
    d2 = math.copysign(math.sqrt(disc), b.t - a.t)
    denom = b.slope - a.slope + 2 * d2
    if denom == 0:
        return None
    return b.t - (b.t - a.t) * (b.slope + d2 - d1) / denom


def _secant_root(a: LinePoint, b: LinePoint) -> float | None:
    """Zero of the line through (t_a, φ'(a)) and (t_b, φ'(b)): the minimiser of the
    quadratic model fitted to the slopes alone (no loss values, which round-off blurs)."""
    if b.slope == a.slope:
        return None
    return (a.t * b.slope - b.t * a.slope) / (b.slope - a.slope)


def approximate_wolfe_search(
    evaluate: Callable[[float], LinePoint],
    start: LinePoint,
    t: float,
    *,
    delta: float = 0.1,
    sigma: float = 0.9,
    epsilon: float = 1e-6,
    max_evals: int = 25,
) -> tuple[LinePoint, int]:
    """Find a step along a descent direction meeting the Wolfe or approximate Wolfe
    conditions (module docstring).

    Args:
        evaluate: t ↦ the point at step t (loss, flat gradient, directional derivative).
        start: the point at t = 0; its slope φ'(0) must be negative.
        t: the first trial step (> 0).
        delta, sigma: the Wolfe constants δ < 1/2 and σ ∈ [δ, 1).
        epsilon: ε_rel; the loss may rise by ε_rel |φ(0)| at an accepted step.
        max_evals: evaluations at most.

    Returns:
        the accepted point — or, if none was found within ``max_evals``, the lower end
        of the last bracket (the last point that descended below the ceiling; ``start``
        itself when there was none) — and the number of evaluations made.

    The search brackets and then narrows an interval [lo, hi] where lo descends
    (φ'(lo) < 0) below the ceiling φ(0) + ε and hi either ascends (φ'(hi) ≥ 0) or lies
    above the ceiling. Trial steps come from the slopes' secant while the loss values
    are within round-off of each other, from the cubic through both ends' values and
    slopes when hi is above the ceiling, each kept inside the middle 80 % of the
    interval (expansion: between 1.1 t and 10 t).
    """
    if not start.slope < 0:
        raise ValueError(f"the search direction must descend: φ'(0) = {start.slope}")
    ceiling = start.loss + epsilon * abs(start.loss)
    wolfe_drop, low_slope = delta * start.slope, sigma * start.slope
    high_slope = (2 * delta - 1) * start.slope

    def accepted(p: LinePoint) -> bool:
        if p.slope < low_slope:
            return False
        wolfe = p.loss <= start.loss + p.t * wolfe_drop
        approximate = p.loss <= ceiling and p.slope <= high_slope
        return wolfe or approximate

    def descends(p: LinePoint) -> bool:
        return p.slope < 0 and p.loss <= ceiling

    lo, hi, evals = start, None, 0
    while evals < max_evals:
        point = evaluate(t)
        evals += 1
        if accepted(point):
            return point, evals
        if descends(point):
            prev, lo = lo, point
            if hi is None:
                guess = _secant_root(prev, lo)
                low, high = 1.1 * lo.t, 10 * lo.t
                t = high if guess is None or guess > high else max(guess, low)
                continue
        else:
            hi = point
        width = hi.t - lo.t
        if width <= 1e-12 * max(hi.t, 1.0):
            break
        guess = _cubic_minimiser(lo, hi) if hi.loss > ceiling else _secant_root(lo, hi)
        low, high = lo.t + 0.1 * width, hi.t - 0.1 * width
        if guess is None or not math.isfinite(guess):
            guess = 0.5 * (lo.t + hi.t)
        t = min(max(guess, low), high)
    return lo, evals


class LBFGS(torch.optim.LBFGS):
    """``torch.optim.LBFGS`` with a round-off-tolerant line search.

    Args:
        params, lr, max_iter, max_eval, tolerance_grad, tolerance_change, history_size:
            as in ``torch.optim.LBFGS``.
        line_search_fn: ``"strong_wolfe"`` or None (torch's optimiser unchanged), or
            ``"approximate_wolfe"`` (:func:`approximate_wolfe_search`), for a loss whose
            round-off hides the last decreases — float32 filters.
        epsilon: ε_rel of the approximate Wolfe conditions.

    With ``"approximate_wolfe"`` one :meth:`step` runs the same L-BFGS iteration as
    torch's (two-loop recursion over the last ``history_size`` pairs, a curvature pair
    kept when yᵀs > 1e-10, the first step scaled to min(1, 1/‖g‖₁)·lr) and the same
    stopping rules; only the step length along each direction is chosen differently.
    The state is kept under torch's keys, so a checkpoint resumes either way.

    With either line search a trial step whose closure raises
    :class:`~torchekf.errors.FilterDivergenceError`, or returns a loss that is not
    finite, counts as φ = +∞ (module docstring); the parameters are put back and
    ``state["diverged_trials"]`` counts such steps. The closure at the current parameters
    (the start of a step) still raises, and a non-finite loss there is a ``ValueError``:
    there is no point to step back to. So does a trial without a line search
    (``line_search_fn=None``). Under several processes (``torch.distributed`` with world
    size > 1) a raising closure is not caught: every rank must run the same evaluations,
    in step with the others' collectives, and a rank that skipped one would pair its next
    all-reduce with the others' last. There the closure returns the wall instead, the
    same +∞ on every rank (the training module's all-reduced loss), and every rank's
    search steps back alike.
    """

    def __init__(
        self,
        params,
        lr: float = 1.0,
        max_iter: int = 20,
        max_eval: int | None = None,
        tolerance_grad: float = 1e-7,
        tolerance_change: float = 1e-9,
        history_size: int = 100,
        line_search_fn: str | None = None,
        epsilon: float = 1e-6,
    ) -> None:
        if line_search_fn is not None and line_search_fn not in LINE_SEARCHES:
            raise ValueError(
                f"line_search_fn must be one of {LINE_SEARCHES} or None, got {line_search_fn!r}"
            )
        if not epsilon >= 0:
            raise ValueError(f"epsilon must be >= 0, got {epsilon}")
        super().__init__(
            params,
            lr=lr,
            max_iter=max_iter,
            max_eval=max_eval,
            tolerance_grad=tolerance_grad,
            tolerance_change=tolerance_change,
            history_size=history_size,
            line_search_fn=None if line_search_fn == "approximate_wolfe" else line_search_fn,
        )
        self.line_search_fn = line_search_fn
        self.epsilon = float(epsilon)

    @torch.no_grad()
    def step(self, closure):  # type: ignore[override]
        """One L-BFGS step (up to ``max_iter`` iterations); ``closure`` re-evaluates the
        loss and its gradients and returns the loss."""
        closure = _finite_at_the_start(closure)
        if self.line_search_fn != "approximate_wolfe":
            return super().step(closure)
        closure = torch.enable_grad()(closure)
        group = self.param_groups[0]
        lr, max_iter, max_eval = float(group["lr"]), group["max_iter"], group["max_eval"]
        tol_grad, tol_change = group["tolerance_grad"], group["tolerance_change"]
        history_size = group["history_size"]
        state = self.state[self._params[0]]
        state.setdefault("func_evals", 0)
        state.setdefault("n_iter", 0)

        orig_loss = closure()
        loss = float(orig_loss)
        evals = 1
        state["func_evals"] += 1
        grad = self._gather_flat_grad()
        if grad.abs().max() <= tol_grad:
            return orig_loss

        d, t = state.get("d"), state.get("t")
        old_dirs, old_stps, ro = state.get("old_dirs"), state.get("old_stps"), state.get("ro")
        h_diag, prev_grad = state.get("H_diag"), state.get("prev_flat_grad")
        n_iter = 0
        while n_iter < max_iter:
            n_iter += 1
            state["n_iter"] += 1
            if state["n_iter"] == 1:
                d, old_dirs, old_stps, ro, h_diag = grad.neg(), [], [], [], 1.0
            else:
                y, s = grad - prev_grad, d * t
                ys = y.dot(s)
                if ys > 1e-10:
                    if len(old_dirs) == history_size:
                        del old_dirs[0], old_stps[0], ro[0]
                    old_dirs.append(y)
                    old_stps.append(s)
                    ro.append(1.0 / ys)
                    h_diag = ys / y.dot(y)
                q = grad.neg()
                alphas = [None] * len(old_dirs)
                for i in range(len(old_dirs) - 1, -1, -1):
                    alphas[i] = old_stps[i].dot(q) * ro[i]
                    q.add_(old_dirs[i], alpha=-alphas[i])
                d = q.mul(h_diag)
                for i in range(len(old_dirs)):
                    beta = old_dirs[i].dot(d) * ro[i]
                    d.add_(old_stps[i], alpha=alphas[i] - beta)
            prev_grad = grad.clone()
            prev_loss = loss
            t = min(1.0, 1.0 / float(grad.abs().sum())) * lr if state["n_iter"] == 1 else lr
            slope = float(grad.double().dot(d.double()))
            if slope > -tol_change:
                break

            start = self._clone_param()

            def evaluate(step: float, d: torch.Tensor = d, start: list = start) -> LinePoint:
                value, g = self._directional_evaluate(closure, start, step, d)
                if not math.isfinite(value):  # a wall: no slope to follow
                    return LinePoint(step, math.inf, g, math.inf)
                return LinePoint(step, value, g, float(g.double().dot(d.double())))

            found, used = approximate_wolfe_search(
                evaluate,
                LinePoint(0.0, loss, grad, slope),
                t,
                epsilon=self.epsilon,
                max_evals=max(max_eval - evals, 1),
            )
            t, loss, grad = found.t, found.loss, found.grad
            self._add_grad(t, d)
            evals += used
            state["func_evals"] += used
            if (
                n_iter == max_iter
                or evals >= max_eval
                or grad.abs().max() <= tol_grad
                or float((d * t).abs().max()) <= tol_change
                or abs(loss - prev_loss) < tol_change
            ):
                break

        state.update(
            d=d,
            t=t,
            old_dirs=old_dirs,
            old_stps=old_stps,
            ro=ro,
            H_diag=h_diag,
            prev_flat_grad=prev_grad,
            prev_loss=prev_loss,
        )
        return orig_loss

    def _directional_evaluate(self, closure, x, t, d):
        """torch's helper for both line searches: the parameters to x + t d, the closure,
        the parameters back to x; returns ``(φ(t), flat gradient)``. A trial at which the
        filter diverges, or whose loss is not finite, returns (+∞, a NaN gradient) and
        counts in ``state["diverged_trials"]`` (class docstring)."""
        try:
            value, grad = super()._directional_evaluate(closure, x, t, d)
        except FilterDivergenceError:
            if _several_processes():
                raise
            self._set_param(x)
            return self._wall(d)
        # torch's helper has put the parameters back already.
        return (value, grad) if math.isfinite(value) else self._wall(d)

    def _wall(self, d: torch.Tensor) -> tuple[float, torch.Tensor]:
        """A diverged trial: counted, and (+∞, a NaN gradient) for the line search."""
        state = self.state[self._params[0]]
        state["diverged_trials"] = state.get("diverged_trials", 0) + 1
        return math.inf, torch.full_like(d, math.nan)


def _finite_at_the_start(closure: Callable[[], torch.Tensor]) -> Callable[[], torch.Tensor]:
    """``closure``, raising ``ValueError`` if its first loss — the start of the step,
    where there is no point to step back to — is not finite."""
    calls = 0

    def checked() -> torch.Tensor:
        nonlocal calls
        loss = closure()
        calls += 1
        value = float(loss.detach()) if torch.is_tensor(loss) else float(loss)
        if calls == 1 and not math.isfinite(value):
            raise ValueError(
                f"the loss at the start of an L-BFGS step is {value}: not finite, and "
                "there is no point to step back to (under several processes: some rank's "
                "filter diverged at the current parameters)"
            )
        return loss

    return checked


def _several_processes() -> bool:
    """Whether this process is one of several (``torch.distributed``, world size > 1)."""
    dist = torch.distributed
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
