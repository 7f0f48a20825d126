"""Human-readable summaries of a filter's parameters and of filter accuracy."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from torchekf.filter import ExtendedKalmanFilter, FilterResult
from torchekf.noise import FullCovariance

__all__ = ["parameter_values", "format_table", "position_rmse", "nis_ratio"]


def _names(obj, attr: str, count: int) -> list[str]:
    names = getattr(obj, attr, None)
    return (
        list(names) if names is not None and len(names) == count else [str(i) for i in range(count)]
    )


def _std_entries(prefix: str, names: list[str], noise) -> list[tuple[str, float]]:
    """``(prefix.std[name], σ)`` pairs; entries held fixed are marked ``(fixed)``. A full
    covariance adds its correlations ``(prefix.corr[a,b], Σ_ab / (σ_a σ_b))``, a < b."""
    fixed = set(getattr(noise, "fixed", ()))
    std = noise.std()
    out = [
        (f"{prefix}.std[{name}]" + (" (fixed)" if i in fixed else ""), value)
        for i, (name, value) in enumerate(zip(names, std.tolist()))
    ]
    if isinstance(noise, FullCovariance):
        corr = noise.matrix() / (std[:, None] * std[None, :])
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                out.append((f"{prefix}.corr[{names[a]},{names[b]}]", corr[a, b].item()))
    return out


@torch.no_grad()
def parameter_values(ekf: ExtendedKalmanFilter) -> dict[str, float]:
    """The values people tune: noise standard deviations, intrinsics, geometry.

    Returns:
        name → value, e.g. ``Q.std[x]``, ``R.camera.std[u]``, ``camera.fx``
        (σ held by a covariance's ``fixed`` indices end in `` (fixed)``;
        a full covariance adds its correlations ``Q.corr[a,b]``),
        ``stereo.baseline`` (a stereo camera's baseline b in meters), ``motion.wheelbase``.
    """
    out: dict[str, float] = {}
    q_names = _names(ekf.motion, "tangent_names", ekf.tangent_dim)
    for key, value in _std_entries("Q", q_names, ekf.process_noise):
        out[key] = value
    for sensor, noise in ekf.measurement_noise.items():
        model = ekf.sensors[sensor]
        names = _names(model, "measurement_names", noise.dim)
        for key, value in _std_entries(f"R.{sensor}", names, noise):
            out[key] = value
        if hasattr(model, "intrinsics"):
            for key, value in model.intrinsics.spec().items():
                out[f"{sensor}.{key}"] = value
        baseline = getattr(model, "baseline", None)
        if isinstance(baseline, torch.Tensor) and baseline.numel() == 1:
            out[f"{sensor}.baseline"] = float(baseline)
    for attr in ("wheelbase", "wheel_diameter", "axle_length"):
        value = getattr(ekf.motion, attr, None)
        if value is not None:
            out[f"motion.{attr}"] = float(value)
    return out


def format_table(
    learned: Mapping[str, float],
    initial: Mapping[str, float] | None = None,
    true: Mapping[str, float] | None = None,
) -> str:
    """A text table parameter | true | initial | learned | error (when true is known)."""
    header = ["parameter"] + (["true"] if true else []) + (["initial"] if initial else [])
    header += ["learned"] + (["error"] if true else [])
    rows = [header]
    for key, value in learned.items():
        row = [key]
        # A σ fixed in one filter may be a plain (learnable) one in the other.
        true_key = key
        if true and key not in true:
            plain = key.removesuffix(" (fixed)")
            true_key = plain if plain in true else f"{plain} (fixed)"
        if true:
            row.append(f"{true[true_key]:.6g}" if true_key in true else "-")
        if initial:
            row.append(f"{initial[key]:.6g}" if key in initial else "-")
        row.append(f"{value:.6g}")
        if true:
            if key.endswith(" (fixed)"):
                row.append("fixed")
            elif key not in true:
                row.append("-")
            elif key.endswith((".cx", ".cy", ".skew")):
                row.append(f"{value - true[key]:+.3f} px")
            elif ".corr[" in key:
                row.append(f"{value - true[key]:+.3f}")
            else:
                row.append(f"{100 * (value / true[key] - 1):+.2f} %")
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def position_rmse(ekf: ExtendedKalmanFilter, result: FilterResult, states: torch.Tensor) -> float:
    """RMSE of the position components (the motion model's ``position_indices``).

    Args:
        ekf: the filter (for the state space and the position indices).
        result: its output over ``(B, T)``.
        states: ground truth ``(B, T, n)``.
    """
    err = ekf.motion.state_space.local(result.mean, states)
    index = list(getattr(ekf.motion, "position_indices", range(err.shape[-1])))
    return err[..., index].pow(2).sum(-1).mean().sqrt().item()


def nis_ratio(result: FilterResult) -> float:
    """Σ NIS / Σ measurement scalars: 1 for a consistent filter."""
    return (result.nis.sum() / result.count.sum().clamp_min(1)).item()
