"""Filtered trajectories as TUM files (``timestamp tx ty tz qx qy qz qw``), as ``evo``
reads them (``evo_traj tum FILE``).

One line per step: the timestamp of step t is t · dt seconds (the initial belief at
step −1 is at −dt), the world position p and the unit quaternion (x, y, z, w) of the
body orientation (:func:`torchekf.trajectory.world_poses`). A state without an
orientation (e.g. a constant-velocity point) gets the identity quaternion, which the
file's header line says.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from torchekf.trajectory import world_poses

__all__ = ["tum_text", "tum_files"]


def tum_text(motion, states: Tensor, dt: float, what: str = "estimate") -> str:
    """TUM text of one trajectory. Args: states ``(T, n)``."""
    p, q = world_poses(motion, states.detach().cpu().double())
    header = f"# torchekf {what}: timestamp tx ty tz qx qy qz qw (step t at t*dt s)\n"
    if q is None:
        q = torch.zeros(p.shape[0], 4, dtype=p.dtype)
        q[:, 3] = 1.0
        header += "# the state has no orientation: the quaternions are the identity\n"
    rows = torch.cat((dt * torch.arange(p.shape[0], dtype=p.dtype)[:, None], p, q), -1)
    return header + "".join(" ".join(repr(v) for v in row) + "\n" for row in rows.tolist())


def tum_files(
    motion,
    means: Tensor,
    dt: float,
    out_dir: Path,
    labels: list[int] | None = None,
    states: Tensor | None = None,
) -> dict[Path, str]:
    """``estimate_<b>.tum`` per sequence (and ``truth_<b>.tum`` with ``states``).

    Args:
        motion: the motion model (for the state layout).
        means: filtered means ``(B, T, n)``.
        dt: step length in seconds.
        out_dir: the directory.
        labels: the index b of each sequence in its data file, for the names (default
            0..B−1).
        states: ground truth ``(B, T, n)``.

    Returns:
        file path → text (not yet written).
    """
    labels = list(range(means.shape[0])) if labels is None else list(labels)
    width = max(3, len(str(max(labels))))
    out = {}
    for row, b in enumerate(labels):
        out[out_dir / f"estimate_{b:0{width}d}.tum"] = tum_text(motion, means[row], dt)
        if states is not None:
            truth = tum_text(motion, states[row], dt, "truth")
            out[out_dir / f"truth_{b:0{width}d}.tum"] = truth
    return out
