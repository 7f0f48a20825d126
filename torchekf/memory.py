"""Process memory: give freed large buffers back to the operating system.

glibc's ``malloc`` serves large blocks with ``mmap`` and unmaps them on ``free`` — until
a large block is freed, after which it raises its mmap threshold so that later blocks of
that size come from the heap, which it keeps. A filter that allocates and frees many
(B, d, d) covariances per step then holds on to all of them: the process's resident
memory grows with the number of steps even where the tensors alive do not (a
checkpointed unroll keeps a few; the heap remembers them all). A fixed threshold keeps
large blocks on ``mmap``, so the resident memory follows the tensors that are alive.

The price is speed: every large block is then mapped afresh and its pages faulted in.
Measured on 2 cores (camera scenarios, float64, forward+backward, checkpointed every 20
steps): the EKF at B = 4096, T = 200 takes 7.6 s with it and 7.2 s without (peak 1.13
and 1.15 GiB; the previous run: 6.9 s and 7.1 s; these times vary by 10 % or more run to
run); with the earlier
checkpointed unroll, which recorded the forward pass, EKF-SLAM with 60 landmarks at
B = 64 kept 4.0 GB without it against 1.0 GB with it.
Use it where memory, not time, is the limit — the training entry point does so when the
filter's unroll is checkpointed (``checkpoint_every``).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["return_freed_memory"]

_M_MMAP_THRESHOLD = -3  # mallopt parameter (glibc malloc.h)


def return_freed_memory(threshold: int = 128 * 1024) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes (its initial value by default).

    A process-wide setting for an application (the training and command-line entry
    points call it); a no-op where the C library is not glibc.

    Returns:
        Whether the setting was applied.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, int(threshold)))
