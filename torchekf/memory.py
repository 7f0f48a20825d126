"""Process memory: give freed large buffers back to the operating system.

glibc's ``malloc`` serves large blocks with ``mmap`` and unmaps them on ``free`` — until
a large block is freed, after which it raises its mmap threshold so that later blocks of
that size come from the heap, which it keeps. A filter that allocates and frees many
(B, d, d) covariances per step then holds on to all of them: the process's resident
memory grows with the number of steps even where the tensors alive do not (a
checkpointed unroll keeps a few; the heap remembers them all). A fixed threshold keeps
large blocks on ``mmap``, so the resident memory follows the tensors that are alive.

The price is speed: every large block is then mapped afresh and its pages faulted in.
Measured on 2 cores (camera scenarios, float64, forward+backward): EKF-SLAM with 60
landmarks at B = 64, T = 200 takes 9.5 s instead of 4.7 s plain (peak 3.4 instead of
4.1 GB) and 11.6 s instead of 8.4 s checkpointed every 20 steps (peak 1.0 instead of
4.0 GB: without the fixed threshold checkpointing saves nothing); the EKF at B = 4096
checkpointed 24.5 s instead of 14.1 s (1.5 instead of 1.9 GB). Use it where memory, not
time, is the limit — the training entry point does so when the filter's unroll is
checkpointed (``checkpoint_every``).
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
