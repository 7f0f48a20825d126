"""Unrolling a recursive filter over time, optionally with a checkpointed backward pass.

A filter is a scan: carry_{t+1}, outputs_t = step(t, carry_t). Backpropagating through T
steps keeps every step's intermediates (for EKF-SLAM a (B, d, d) covariance and its
products per step). With ``checkpoint_every = c`` the steps run in chunks of c, each one
an autograd function whose forward runs without recording (no graph, nothing saved but
its input carry) and whose backward recomputes the chunk with recording and
differentiates it. Peak memory then grows as T/c carries plus one chunk's
intermediates — with c ≈ √T, as √T — for one more forward pass without recording; the
gradients are the same (the same operations are recomputed).

The step reads the run's tensors from ``inputs`` (controls, measurements, noise
matrices) and the models' own ``leaves`` (parameters, buffers); a chunk differentiates
w.r.t. exactly these and its carry. The recomputation runs in the backward pass, so the
models must hold the same parameters then as in the forward pass (a
``torch.func.functional_call`` that has returned is not seen). A chunk has no second
derivatives (``create_graph=True`` raises): run those unrolls plainly.

The loop, and a chunk's recomputation, run with Python's cyclic garbage collector
paused (:func:`collector_paused`).
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext

import torch
from torch import Tensor

from torchekf.errors import FilterDivergenceError

__all__ = ["scan", "collector_paused"]

Step = Callable[
    [int, tuple[Tensor, ...], tuple[Tensor, ...]], tuple[tuple[Tensor, ...], tuple[Tensor, ...]]
]


@contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off within the block, on again after it (if it
    was on).

    A time loop allocates a few dozen short-lived Python objects per step (tensor
    handles, tuples), which reference counting frees; but they count towards the
    collector's thresholds, and its full passes traverse every object the process
    holds — after a ``torch.compile``, half a million: 0.3 s each on 2 cores, a quarter
    of a compiled B = 1 run's time (three full passes in 10 runs of 1000 steps). Any
    reference cycles the block leaves are collected after it.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _run(
    step: Step,
    carry: tuple[Tensor, ...],
    inputs: tuple[Tensor, ...],
    start: int,
    stop: int,
    num_rows: int,
    context: Callable[[], AbstractContextManager] = nullcontext,
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """Steps start..stop−1 within ``context()``; returns the carry and the outputs,
    stacked along dimension 1 (the last ``num_rows`` concatenated along dimension 0)."""
    outputs = []
    with context():
        for t in range(start, stop):
            try:
                carry, out = step(t, carry, inputs)
            except FilterDivergenceError as err:
                raise err.at(step=t) from None
            outputs.append(out)
    per_output = list(zip(*outputs))
    stacked = len(per_output) - num_rows
    return carry, (
        *(torch.stack(o, 1) for o in per_output[:stacked]),
        *(torch.cat(o, 0) for o in per_output[stacked:]),
    )


class _Checkpointed(torch.autograd.Function):
    """A chunk of steps: forward without recording, backward by recomputing it."""

    @staticmethod
    def forward(ctx, chunk, sizes: tuple[int, int], *tensors: Tensor) -> tuple[Tensor, ...]:
        # Held by reference, not saved: the carry is this chunk's own, the inputs and
        # leaves are the caller's and stay alive with the graph.
        ctx.chunk, ctx.sizes, ctx.tensors = chunk, sizes, tensors
        num_carry, num_inputs = sizes
        # Nothing is recorded here: detached, every chunk's tensors arrive alike (the
        # first chunk's carry needs no gradient, a later one's, an output of the chunk
        # before, does), so that a compiled step is one graph for all chunks, not two.
        outputs = chunk(*(t.detach() for t in tensors[: num_carry + num_inputs]))
        ctx.mark_non_differentiable(*(o for o in outputs if not o.is_floating_point()))
        return outputs

    @staticmethod
    def backward(ctx, *grad_outputs: Tensor | None) -> tuple[Tensor | None, ...]:
        if torch.is_grad_enabled():
            raise RuntimeError(
                "a checkpointed unroll (checkpoint_every) has no second derivatives "
                "(create_graph=True): run it with checkpoint_every=None"
            )
        needs = ctx.needs_input_grad[2:]
        cut = sum(ctx.sizes)
        # Carry and inputs are cut from their history, so that the recomputation's
        # gradient stops at them (the outer graph carries it on); leaves are leaves.
        fresh = tuple(t.detach().requires_grad_(n) for t, n in zip(ctx.tensors[:cut], needs))
        wrt = [t for t, n in zip(fresh + ctx.tensors[cut:], needs) if n]
        with torch.enable_grad(), collector_paused():
            outputs = ctx.chunk(*fresh)
        pairs = [(o, g) for o, g in zip(outputs, grad_outputs) if g is not None and o.requires_grad]
        grads = [None] * len(wrt)
        if pairs and wrt:
            grads = torch.autograd.grad(
                [o for o, _ in pairs], wrt, [g for _, g in pairs], allow_unused=True
            )
        grads = iter(grads)
        return (None, None, *(next(grads) if n else None for n in needs))


def scan(
    step: Step,
    carry: Sequence[Tensor],
    num_steps: int,
    checkpoint_every: int | None = None,
    inputs: Sequence[Tensor] = (),
    leaves: Sequence[Tensor] = (),
    num_rows: int = 0,
    context: Callable[[], AbstractContextManager] = nullcontext,
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """Run ``step`` for t = 0..T−1 and stack its per-step outputs along dimension 1.

    Args:
        step: ``step(t, carry, inputs) -> (carry, outputs)``, all tuples of tensors;
            outputs have a leading batch dimension ``(B, ...)`` and the same shapes every
            step.
        carry: the initial carry.
        num_steps: T ≥ 1.
        checkpoint_every: chunk length c for a checkpointed backward pass (module
            docstring); None (or when no gradient is being recorded) runs plainly.
        inputs: tensors passed to every step as they are (e.g. the whole run's
            controls, noise matrices), which may need gradients.
        leaves: with ``checkpoint_every``, the leaf tensors that ``step`` reads by
            itself (the models' parameters and buffers) and that may need gradients;
            a tensor that is neither carry, input nor leaf gets no gradient through a
            checkpointed chunk.
        num_rows: the last ``num_rows`` outputs are rows ``(N_t, ...)`` whose number
            varies from step to step: they are concatenated over t to ``(Σ_t N_t, ...)``
            instead of stacked.
        context: a context manager factory entered around every run of steps: the whole
            loop, or each chunk's forward pass and its recomputation in the backward pass
            (settings that the steps need wherever they run, once per run of steps
            instead of once per step).

    Returns:
        ``(final carry, outputs)`` with each output stacked to ``(B, T, ...)`` (rows
        concatenated).
    """
    if checkpoint_every is not None and int(checkpoint_every) < 1:
        raise ValueError(f"checkpoint_every must be >= 1 or None, got {checkpoint_every!r}")
    carry, inputs = tuple(carry), tuple(inputs)
    with collector_paused():
        if checkpoint_every is None or not torch.is_grad_enabled():
            return _run(step, carry, inputs, 0, num_steps, num_rows, context)
        every = int(checkpoint_every)
        return _checkpointed(step, carry, inputs, leaves, num_steps, every, num_rows, context)


def _checkpointed(
    step: Step,
    carry: tuple[Tensor, ...],
    inputs: tuple[Tensor, ...],
    leaves: Sequence[Tensor],
    num_steps: int,
    checkpoint_every: int,
    num_rows: int,
    context: Callable[[], AbstractContextManager],
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """:func:`scan` in chunks of ``checkpoint_every`` steps, each a :class:`_Checkpointed`."""
    leaves = tuple(p for p in leaves if p.requires_grad)
    num_carry = len(carry)
    chunks = []
    for start in range(0, num_steps, checkpoint_every):
        stop = min(start + checkpoint_every, num_steps)

        def chunk(*state: Tensor, start: int = start, stop: int = stop) -> tuple[Tensor, ...]:
            own, given = state[:num_carry], state[num_carry:]
            new, outputs = _run(step, own, given, start, stop, num_rows, context)
            return (*new, *outputs)

        sizes = (num_carry, len(inputs))
        result = _Checkpointed.apply(chunk, sizes, *carry, *inputs, *leaves)
        carry, stacked = tuple(result[:num_carry]), result[num_carry:]
        chunks.append(stacked)
    per_output = list(zip(*chunks))
    stacked = len(per_output) - num_rows
    return carry, tuple(
        torch.cat(parts, 1 if i < stacked else 0) for i, parts in enumerate(per_output)
    )
