"""Hints to inductor, the compiler behind ``torch.compile``, for the compiled filter step.

Inductor fuses a step's elementwise operations into loops and recomputes an
intermediate value that it does not store in every loop that reads it, once per element
read. A value computed per sample and read by each of the sample's packed rows (cos θ
and sin θ of a planar pose, read by every landmark measured from that pose) is then
recomputed per row and per entry of each row's Jacobian. On the default camera scenario
at B = 4096, sine and cosine took about a third of the compiled step's kernel time
(``perf``) before :func:`computed_once` stored them.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["computed_once"]


def computed_once(value: Tensor) -> Tensor:
    """``value`` itself, stored once per element by a compiled step.

    Eagerly (``torch.compiler.is_compiling()`` false) it returns ``value`` unchanged.
    Under ``torch.compile`` it writes ``value`` row by row into a new buffer
    (``index_put`` over all of its rows), which inductor stores instead of inlining the
    computation into every reader. The values are the same, bit for bit, and so are
    the gradients (the backward of ``index_put`` gathers the same rows).

    Args:
        value: ``(B, …)``.

    Returns:
        ``(B, …)``.
    """
    if not torch.compiler.is_compiling():
        return value
    rows = torch.arange(value.shape[0], device=value.device)
    return value.new_empty(value.shape).index_put((rows,), value)
