"""Pictures of a filter run (matplotlib, PNG): trajectory with 2σ ellipses, NIS per step
with its χ² band, innovation histograms against N(0, 1), parameter convergence.

Figures are built with :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no
global backend): nothing here changes a user's interactive matplotlib session, and no
display is needed. Each writer saves through a temporary file renamed on success.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import Tensor

from torchekf.checks import staged_outputs
from torchekf.consistency import ConsistencyReport
from torchekf.io import run_on_data
from torchekf.trajectory import position_covariance, world_poses

__all__ = [
    "plot_trajectory",
    "plot_nis",
    "plot_innovations",
    "plot_convergence",
    "standardized_innovations",
]

_DPI = 80


def _figure(width: float = 7.0, height: float = 4.5):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _save(fig, path: str | Path) -> Path:
    """Save as a 128-colour palette PNG: a third of the size of full colour for these
    line plots, with no visible difference."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    buffer.seek(0)
    image = Image.open(buffer).convert("RGB").quantize(colors=128)
    path = Path(path)
    with staged_outputs([path]) as (tmp,):
        image.save(tmp, format="png", optimize=True)
    return path


def _ellipse(center: Tensor, cov: Tensor, scale: float = 2.0, points: int = 48) -> Tensor:
    """Points of the ellipse {c + scale · L u, |u| = 1}, L Lᵀ = cov (2 × 2)."""
    angle = torch.linspace(0, 2 * math.pi, points, dtype=cov.dtype)
    circle = torch.stack((torch.cos(angle), torch.sin(angle)), -1)
    chol = torch.linalg.cholesky(cov + 1e-18 * torch.eye(2, dtype=cov.dtype))
    return center + scale * circle @ chol.T


def plot_trajectory(
    motion,
    mean: Tensor,
    cov: Tensor,
    path: str | Path,
    states: Tensor | None = None,
    every: int | None = None,
    title: str = "trajectory",
) -> Path:
    """x–y of one sequence: estimate, truth (when given) and 2σ position ellipses.

    Args:
        motion: the motion model (state layout).
        mean: filtered means ``(T, n)``.
        cov: filtered covariances ``(T, d, d)``.
        path: the PNG file.
        states: ground truth ``(T, n)``.
        every: draw an ellipse every ``every`` steps (default: about 15 along the path).
        title: the figure title.
    """
    mean, cov = mean.detach().cpu().double(), cov.detach().cpu().double()
    p, _ = world_poses(motion, mean)
    pos_cov = position_covariance(motion, mean, cov)[..., :2, :2]
    truth = None if states is None else world_poses(motion, states.detach().cpu().double())[0]
    steps = len(p)
    every = every or max(1, steps // 15)
    # Right panel: a window of ≈ 10 % of the steps, where the ellipses are visible.
    width = max(2, steps // 10)
    window = range(max(0, steps // 2 - width // 2), min(steps, steps // 2 + width // 2 + 1))
    fig = _figure(10.0, 4.6)
    full, zoom = fig.subplots(1, 2)
    for ax, shown, stride in ((full, range(steps), every), (zoom, window, 1)):
        sl = slice(shown.start, shown.stop)
        if truth is not None:
            ax.plot(
                truth[sl, 0],
                truth[sl, 1],
                color="0.2",
                lw=1.5,
                marker="." if ax is zoom else None,
                label="truth",
            )
        ax.plot(
            p[sl, 0],
            p[sl, 1],
            color="C0",
            lw=1.2,
            marker="." if ax is zoom else None,
            label="estimate",
        )
        for i, t in enumerate(shown[::stride]):
            ring = _ellipse(p[t, :2], pos_cov[t])
            ax.plot(
                ring[:, 0], ring[:, 1], color="C1", lw=0.8, label="2σ ellipse" if i == 0 else None
            )
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    full.plot(p[sl, 0], p[sl, 1], color="C3", lw=3, alpha=0.5, label="zoomed part")
    full.set_title(f"{steps} steps, ellipses every {every}", fontsize=9)
    zoom.set_title(f"zoom: steps {window.start}–{window.stop - 1}, ellipse every step", fontsize=9)
    full.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_nis(report: ConsistencyReport, path: str | Path, title: str = "NIS per step") -> Path:
    """Time-resolved NIS ratio Σ_b NIS_bt / N_t per sensor with its two-sided χ² band
    (and NEES when the report has it); 1 is consistent."""
    tests = report.tests
    fig = _figure(7.0, 2.2 + 1.6 * len(tests))
    axes = fig.subplots(len(tests), 1, sharex=True, squeeze=False)[:, 0]
    pct = f"{100 * report.level:g} %"
    for ax, test in zip(axes, tests):
        steps = torch.arange(len(test.step_ratio))
        ax.fill_between(
            steps, test.step_low, test.step_high, color="C2", alpha=0.25, label=f"χ² {pct} band"
        )
        ax.plot(steps, test.step_ratio, color="C0", lw=1.0, label=f"{test.name} / dof")
        ax.axhline(1.0, color="0.3", lw=0.8, ls="--", label="consistent (1)")
        verdict = "pass" if test.passed else "FAIL"
        ax.set_title(
            f"{test.name}: ratio {test.ratio:.3f}, {test.steps_outside}/{test.steps_tested} "
            f"steps outside (≤ {test.steps_allowed}): {verdict}",
            fontsize=9,
        )
        ax.set_ylabel("statistic / dof [-]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("step t")
    fig.suptitle(title)
    return _save(fig, path)


def standardized_innovations(
    innovations: Tensor, innovation_covs: Tensor, used: Tensor
) -> list[Tensor]:
    """Per measured component j, y_j / √S_jj over every used block (N(0, 1) if consistent).

    Args:
        innovations: ``(B, T, K, m)``.
        innovation_covs: per-block S ``(B, T, K, m, m)``.
        used: bool ``(B, T, K)``.

    Returns:
        m tensors of the used blocks' standardised values.
    """
    var = innovation_covs.diagonal(dim1=-2, dim2=-1)
    out = []
    for j in range(innovations.shape[-1]):
        y, v = innovations[..., j][used], var[..., j][used]
        out.append((y / v.clamp_min(1e-300).sqrt()).detach().cpu().double())
    return out


def plot_innovations(
    innovations: Mapping[str, Tensor],
    innovation_covs: Mapping[str, Tensor],
    used: Mapping[str, Tensor],
    names: Mapping[str, Sequence[str]],
    path: str | Path,
    title: str = "standardised innovations",
) -> Path:
    """Histograms of the standardised innovations per sensor and component against the
    N(0, 1) density.

    Args:
        innovations, innovation_covs, used: per sensor, as in
            :func:`standardized_innovations`.
        names: per sensor, its measurement component names.
        path: the PNG file.
        title: the figure title.
    """
    panels = []
    for sensor in innovations:
        values = standardized_innovations(
            innovations[sensor], innovation_covs[sensor], used[sensor]
        )
        labels = list(names.get(sensor) or [str(j) for j in range(len(values))])
        panels += [(f"{sensor}: {labels[j]}", v) for j, v in enumerate(values) if v.numel()]
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = _figure(3.0 * cols, 2.4 * rows + 0.6)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    grid = torch.linspace(-4.5, 4.5, 200)
    density = torch.exp(-0.5 * grid**2) / math.sqrt(2 * math.pi)
    for ax, (label, v) in zip(axes, panels):
        ax.hist(
            v.clamp(-4.5, 4.5).numpy(),
            bins=45,
            range=(-4.5, 4.5),
            density=True,
            color="C0",
            alpha=0.6,
            label=f"data (n={v.numel()})",
        )
        ax.plot(grid, density, color="C3", lw=1.2, label="N(0, 1)")
        ax.set_title(f"{label}  (mean {v.mean():+.2f}, std {v.std():.2f})", fontsize=9)
        ax.set_xlabel("y / √S [σ]")
        ax.set_ylabel("density")
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(title)
    return _save(fig, path)


def plot_convergence(
    history: Sequence[Mapping[str, float]],
    path: str | Path,
    true: Mapping[str, float] | None = None,
    title: str = "parameter convergence",
) -> Path:
    """Learned values per epoch (row 0 = the initial values).

    With ``true`` values: the relative error 100 (v / v_true − 1) % per parameter
    (symmetric-log axis, so ×3 starts and 0.01 % ends both show); without: each value
    divided by its initial value.

    Args:
        history: per epoch, parameter name → value; the first entry is the initial one.
        path: the PNG file.
        true: name → true value (or a reference), when known.
        title: the figure title.
    """
    if len(history) < 1:
        raise ValueError("plot_convergence needs at least the initial values")
    fig = _figure(7.5, 4.5)
    ax = fig.add_subplot()
    epochs = list(range(-1, len(history) - 1))
    # Values that never move (fixed σ, an unlearned skew) would only clutter the legend.
    keys = [k for k in history[0] if len({h.get(k) for h in history}) > 1]
    for i, key in enumerate(keys):
        values = torch.tensor([h.get(key, math.nan) for h in history], dtype=torch.float64)
        if true and key in true and true[key] != 0:
            y = 100 * (values / true[key] - 1)
        else:
            y = values / values[0]
        ax.plot(
            epochs,
            y,
            marker="o",
            ms=3,
            lw=1.0,
            color=f"C{i % 10}",
            ls="-" if i < 10 else "--",
            label=key,
        )
    if true:
        ax.set_yscale("symlog", linthresh=0.1)
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_ylabel("error vs truth [%] (symlog)")
    else:
        ax.set_ylabel("value / initial value [-]")
    ax.set_xlabel("epoch (−1 = initial)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return _save(fig, path)


def plot_filter_run(
    ekf,
    data: Mapping[str, Tensor],
    out_dir: str | Path,
    sequence: int = 0,
    level: float = 0.95,
    report: ConsistencyReport | None = None,
) -> list[Path]:
    """``trajectory.png`` (one sequence), ``nis.png`` and ``innovations.png`` of ``ekf`` on
    a data dict (:func:`torchekf.io.load_data`).

    Args:
        ekf: the filter.
        data: the data (``states``, when present, are drawn as the truth).
        out_dir: the directory the PNGs go to.
        sequence: the sequence of the trajectory plot.
        level: the χ² band's level.
        report: a :func:`~torchekf.consistency.check_consistency` report of the same
            run, to reuse (computed otherwise).

    Returns:
        The paths (``innovations.png`` only when the filter keeps its innovations).
    """
    from torchekf.consistency import check_consistency

    out_dir = Path(out_dir)
    batch = data["controls"].shape[0]
    if not 0 <= sequence < batch:
        raise ValueError(f"sequence {sequence} out of range: the data has {batch} sequences")
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    with torch.no_grad():
        result = run_on_data(ekf, data)
    report = report or check_consistency(ekf, data, level)
    states = data["states"][sequence] if "states" in data else None
    names = {n: getattr(ekf.sensors[n], "measurement_names", None) for n in sensors}
    paths = [
        plot_trajectory(
            ekf.motion,
            result.mean[sequence],
            result.cov[sequence],
            out_dir / "trajectory.png",
            states,
            title=f"trajectory of sequence {sequence}: estimate vs truth, 2σ ellipses",
        ),
        plot_nis(report, out_dir / "nis.png"),
    ]
    if result.innovations:  # a filter with its own unroll (EKF-SLAM) may keep none
        paths.append(
            plot_innovations(
                result.innovations,
                result.innovation_covs,
                result.masks,
                names,
                out_dir / "innovations.png",
            )
        )
    return paths
