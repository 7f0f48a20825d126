"""Standard errors of learned values from the observed Fisher information.

With θ the flat vector of the filter's learnable (raw) parameters — log σ, relative
focal changes, principal-point offsets in 100 px, … — and the full-batch innovation
negative log-likelihood over every sequence,

    L(θ) = −Σ_b Σ_t log p(y_bt | y_b,<t; θ),

the observed information at the estimate θ̂ is the Hessian H = ∇²L(θ̂) (exact second
derivatives by double back-propagation through the filter, summed over chunks of
sequences), and the asymptotic covariance of θ̂ is H⁻¹. The values people read
v = g(θ) (σ, f, c, b, … as :func:`torchekf.report.parameter_values` reports them) get
theirs by the delta method:

    Cov(v̂) ≈ J H⁻¹ Jᵀ,   J = ∂g/∂θ,   SE(v̂_i) = √Cov_ii.

``parameter_values`` returns plain floats, so J is taken by central differences of it
(step 1e-6 in θ; g is smooth — exponentials and affine maps — so the error is ~1e-10
relative), which keeps this module free of any knowledge of the models.

Raw entries that no reported value depends on (σ held by a covariance's ``fixed``) are
left out of θ. **Identifiability.** With H = V Λ Vᵀ, directions with λ ≤ ``rtol`` · λ_max (or λ ≤ 0)
are not determined by the data. A value whose gradient row J_i has a component along one
of them (more than 1e-6 of |J_i|) is flagged *not identifiable* and gets SE = ∞; the
others use the pseudo-inverse over the determined directions. The condition number
λ_max / λ_min is reported. A negative eigenvalue means θ̂ is not a minimum (the fit has
not converged); it is flagged as well.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass

import torch
from torch import Tensor

from torchekf.filter import temporarily
from torchekf.report import parameter_values

__all__ = ["StandardErrors", "innovation_nll", "nll_hessian", "standard_errors", "format_errors"]


@dataclass
class StandardErrors:
    """The result of :func:`standard_errors`.

    Attributes:
        values: name → learned value (as ``parameter_values``).
        errors: name → standard error (0 for values no learnable parameter moves,
            ∞ for values the data cannot identify).
        identifiable: name → False when flagged.
        raw_names: the learnable parameters' entries that some reported value depends
            on, in θ's order (the rows of H).
        eigenvalues: of H, ascending ``(P,)``.
        condition: λ_max / λ_min (∞ if λ_min ≤ 0).
        converged: H is positive definite (θ̂ is a local minimum).
    """

    values: dict[str, float]
    errors: dict[str, float]
    identifiable: dict[str, bool]
    raw_names: list[str]
    eigenvalues: Tensor
    condition: float
    converged: bool


def _learnable(ekf) -> list[tuple[str, torch.nn.Parameter]]:
    params = [(n, p) for n, p in ekf.named_parameters() if p.requires_grad]
    if not params:
        raise ValueError("the filter has no learnable parameter: nothing to give an error for")
    return params


def innovation_nll(ekf, data: Mapping[str, Tensor], index: slice = slice(None)) -> Tensor:
    """−Σ log p(y) of the sequences ``index`` of a data dict (npz format): a sum, not a
    mean, so that its Hessian is the observed information."""
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    result = ekf(
        data["controls"][index],
        {n: data[f"meas_{n}"][index] for n in sensors},
        data["initial_mean"][index],
        data["initial_cov"][index],
        float(data["dt"]),
        {n: data[f"mask_{n}"][index] for n in sensors if f"mask_{n}" in data},
        return_innovations=False,
    )
    return -result.log_likelihood.sum()


def nll_hessian(
    ekf,
    data: Mapping[str, Tensor],
    chunk: int | None = None,
    loss: Callable[..., Tensor] = innovation_nll,
    active: Tensor | None = None,
    rows_per_pass: int = 1,
) -> tuple[Tensor, list[str]]:
    """H = ∇²L(θ) at the filter's current parameters, θ = its learnable parameters flat.

    Args:
        ekf: the filter.
        data: a data dict; L sums over all its sequences.
        chunk: sequences per double back-propagation; None (default) = all at once, the
            fastest (the filter's cost is largely per-op overhead: on the default
            scenario 256 sequences at once take 34 s and 1.7 GB); a chunk bounds the
            memory of the double back-propagation graph.
        loss: ``loss(ekf, data, index) -> scalar`` (default :func:`innovation_nll`).
        active: bool ``(P,)``: the entries of θ whose rows (and columns) are wanted;
            the others are left 0 and cost nothing (default: all).
        rows_per_pass: rows of H per second back-propagation. Row i is
            ∂(∂L/∂θ_i)/∂θ = (∂g/∂θ)ᵀ e_i for the one-hot e_i; k rows at once
            back-propagate k one-hot vectors through the same graph
            (``is_grads_batched``): fewer passes over the graph's many small
            operations, each k times larger, so time falls and memory grows with k.

    Returns:
        ``(H (P, P), names)`` with one name per entry of θ (``param[i]``).
    """
    if isinstance(rows_per_pass, bool) or not isinstance(rows_per_pass, int) or rows_per_pass < 1:
        raise ValueError(f"rows_per_pass must be an integer ≥ 1, got {rows_per_pass!r}")
    params = _learnable(ekf)
    shapes = [p.shape for _, p in params]
    sizes = [p.numel() for _, p in params]
    names = [f"{n}[{i}]" if p.numel() > 1 else n for n, p in params for i in range(p.numel())]
    flat0 = torch.cat([p.detach().reshape(-1) for _, p in params])
    batch = data["controls"].shape[0]
    step = batch if chunk is None else int(chunk)
    hess = flat0.new_zeros(flat0.numel(), flat0.numel())
    with _plain_unroll(ekf):
        for start in range(0, batch, step):
            flat = flat0.clone().requires_grad_(True)
            parts = torch.split(flat, sizes)
            override = {n: part.reshape(s) for (n, _), part, s in zip(params, parts, shapes)}
            value = loss(_Substituted(ekf, override), data, slice(start, start + step))
            (grad,) = torch.autograd.grad(value, flat, create_graph=True)
            if not grad.requires_grad:
                continue  # L is linear in θ: H is 0
            wanted = torch.arange(flat.numel()) if active is None else active.nonzero()[:, 0]
            for rows in torch.split(wanted.to(flat.device), rows_per_pass):
                onehot = torch.zeros(len(rows), flat.numel(), dtype=grad.dtype, device=grad.device)
                onehot[torch.arange(len(rows)), rows] = 1.0
                (block,) = torch.autograd.grad(
                    grad,
                    flat,
                    grad_outputs=onehot if len(rows) > 1 else onehot[0],
                    retain_graph=True,
                    allow_unused=True,
                    is_grads_batched=len(rows) > 1,
                )
                if block is not None:
                    hess[rows] += block.detach().reshape(len(rows), -1)
    return 0.5 * (hess + hess.T), names


def _plain_unroll(ekf) -> AbstractContextManager[None]:
    """Run ``ekf`` with its step uncompiled and its unroll not checkpointed: neither a
    compiled step nor a checkpointed chunk has a double backward, which the Hessian
    needs (and a chunk's recomputation would not see the substituted parameters)."""
    return temporarily(ekf, compile_step=False, checkpoint_every=None)


class _Substituted:
    """Calls ``ekf`` with some parameters replaced (``torch.func.functional_call``)."""

    def __init__(self, ekf, override: dict[str, Tensor]) -> None:
        self.ekf, self.override = ekf, override

    def __call__(self, *args, **kwargs):
        from torch.func import functional_call

        return functional_call(self.ekf, self.override, args, kwargs)


def _value_jacobian(ekf, step: float = 1e-6) -> tuple[dict[str, float], Tensor]:
    """parameter_values(ekf) and its Jacobian w.r.t. θ by central differences."""
    params = _learnable(ekf)
    values = parameter_values(ekf, learnable_only=True)
    keys = list(values)
    cols = []
    with torch.no_grad():
        for _, p in params:
            flat = p.view(-1)
            for i in range(flat.numel()):
                saved = flat[i].item()
                flat[i] = saved + step
                plus = parameter_values(ekf, learnable_only=True)
                flat[i] = saved - step
                minus = parameter_values(ekf, learnable_only=True)
                flat[i] = saved
                cols.append([(plus[k] - minus[k]) / (2 * step) for k in keys])
    return values, torch.tensor(cols, dtype=torch.float64).T


def standard_errors(
    ekf,
    data: Mapping[str, Tensor],
    chunk: int | None = None,
    rtol: float = 1e-9,
    rows_per_pass: int = 1,
) -> StandardErrors:
    """Standard errors of every reported value, with identifiability flags.

    Args:
        ekf: the filter at its estimate θ̂ (e.g. after fitting).
        data: the data it was fitted to (a data dict).
        chunk: sequences per Hessian chunk (see :func:`nll_hessian`).
        rtol: eigenvalues ≤ rtol · λ_max count as not determined.
        rows_per_pass: Hessian rows per second back-propagation (see
            :func:`nll_hessian`).

    Returns:
        :class:`StandardErrors`.
    """
    values, jac = _value_jacobian(ekf)
    # Raw entries no reported value moves with (σ held by `fixed`) carry no information
    # to report and would only add zero rows to H: they are left out.
    active = jac.abs().sum(0) > 0
    hess, raw_names = nll_hessian(ekf, data, chunk, active=active, rows_per_pass=rows_per_pass)
    hess = hess.double().cpu()[active][:, active]
    jac = jac[:, active]
    raw_names = [n for n, a in zip(raw_names, active.tolist()) if a]
    eig, vec = torch.linalg.eigh(hess)
    top = eig.abs().max().clamp_min(1e-300)
    determined = eig > rtol * top
    converged = bool((eig > 0).all())
    condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    proj = jac @ vec  # (V, P): J_i along each eigenvector
    norms = jac.norm(dim=1)
    errors, identifiable = {}, {}
    for i, key in enumerate(values):
        if norms[i] == 0:
            errors[key], identifiable[key] = 0.0, True  # no learnable parameter moves it
            continue
        leak = proj[i, ~determined].abs().max() if (~determined).any() else torch.tensor(0.0)
        if leak > 1e-6 * norms[i]:
            errors[key], identifiable[key] = math.inf, False
            continue
        var = (proj[i, determined] ** 2 / eig[determined]).sum()
        errors[key], identifiable[key] = float(var.sqrt()), True
    return StandardErrors(values, errors, identifiable, raw_names, eig, condition, converged)


def format_errors(se: StandardErrors) -> str:
    """A text table parameter | value | standard error | relative | note, and a summary."""
    rows = [["parameter", "value", "std. error", "relative", "note"]]
    for key, value in se.values.items():
        err = se.errors[key]
        if not se.identifiable[key]:
            rows.append([key, f"{value:.6g}", "inf", "-", "NOT IDENTIFIABLE from these data"])
        elif err == 0:
            rows.append([key, f"{value:.6g}", "-", "-", "not learned"])
        else:
            rel = f"{100 * err / abs(value):.3g} %" if value else "-"
            rows.append([key, f"{value:.6g}", f"{err:.3g}", rel, ""])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    summary = (
        f"observed Fisher information (Hessian of the NLL over {len(se.raw_names)} raw "
        f"parameters): condition number {se.condition:.3g}"
    )
    if not se.converged:
        summary += "; NOT positive definite: the fit is not at a minimum"
    if not all(se.identifiable.values()):
        summary += "; near-singular: some values are not identifiable"
    return "\n".join([summary, *lines])
