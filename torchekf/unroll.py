"""Unrolling a recursive filter over time, optionally with a checkpointed backward pass.

A filter is a scan: carry_{t+1}, outputs_t = step(t, carry_t). Backpropagating through T
steps keeps every step's intermediates (for EKF-SLAM a (B, d, d) covariance and its
products per step). With ``checkpoint_every = c`` the steps run in chunks of c under
``torch.utils.checkpoint``: only the carries at chunk boundaries and the (small) per-step
outputs are kept, and each chunk is recomputed in the backward pass. Peak memory then
grows as T/c carries plus one chunk's intermediates — with c ≈ √T, as √T — for about one
more forward pass of compute; the gradients are the same (the same operations are
recomputed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from torchekf.errors import FilterDivergenceError

__all__ = ["scan"]

Step = Callable[[int, tuple[Tensor, ...]], tuple[tuple[Tensor, ...], tuple[Tensor, ...]]]


def _run(
    step: Step, carry: tuple[Tensor, ...], start: int, stop: int
) -> tuple[tuple[Tensor, ...], list[tuple[Tensor, ...]]]:
    outputs = []
    for t in range(start, stop):
        try:
            carry, out = step(t, carry)
        except FilterDivergenceError as err:
            raise err.at(step=t) from None
        outputs.append(out)
    return carry, outputs


def scan(
    step: Step,
    carry: Sequence[Tensor],
    num_steps: int,
    checkpoint_every: int | None = None,
) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
    """Run ``step`` for t = 0..T−1 and stack its per-step outputs along dimension 1.

    Args:
        step: ``step(t, carry) -> (carry, outputs)``, both tuples of tensors; outputs
            have a leading batch dimension ``(B, ...)`` and the same shapes every step.
        carry: the initial carry.
        num_steps: T ≥ 1.
        checkpoint_every: chunk length c for a checkpointed backward pass (module
            docstring); None (or when no gradient is being recorded) runs plainly.

    Returns:
        ``(final carry, outputs)`` with each output stacked to ``(B, T, ...)``.
    """
    if checkpoint_every is not None and int(checkpoint_every) < 1:
        raise ValueError(f"checkpoint_every must be >= 1 or None, got {checkpoint_every!r}")
    carry = tuple(carry)
    if checkpoint_every is None or not torch.is_grad_enabled():
        carry, outputs = _run(step, carry, 0, num_steps)
        return carry, tuple(torch.stack(o, 1) for o in zip(*outputs))
    chunks = []
    for start in range(0, num_steps, int(checkpoint_every)):
        stop = min(start + int(checkpoint_every), num_steps)

        def chunk(*state: Tensor, start: int = start, stop: int = stop) -> tuple[Tensor, ...]:
            new, outputs = _run(step, state, start, stop)
            return (*new, *(torch.stack(o, 1) for o in zip(*outputs)))

        result = checkpoint(chunk, *carry, use_reentrant=False)
        carry, stacked = tuple(result[: len(carry)]), result[len(carry) :]
        chunks.append(stacked)
    return carry, tuple(torch.cat(parts, 1) for parts in zip(*chunks))
