"""Human-readable summaries of a filter's parameters and of filter accuracy."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from torchekf.filter import ExtendedKalmanFilter, FilterResult
from torchekf.noise import FullCovariance
from torchekf.parameters import Calibration

__all__ = [
    "format_table",
    "map_rmse",
    "named_calibration",
    "nis_ratio",
    "parameter_entries",
    "parameter_values",
    "position_rmse",
]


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


def named_calibration(ekf: ExtendedKalmanFilter) -> list[tuple[str, Calibration]]:
    """Every declared calibration value of the filter's models, with its owner's prefix.

    Returns:
        ``(prefix, calibration)`` pairs: ``"motion"`` for the motion model, the sensor
        name for each sensor, in the filter's order.
    """
    owners = [("motion", ekf.motion), *ekf.sensors.items()]
    return [(prefix, c) for prefix, model in owners for c in model.calibration()]


@torch.no_grad()
def parameter_entries(ekf: ExtendedKalmanFilter) -> dict[str, tuple[float, str, bool]]:
    """Every reported value with its unit and error style.

    Returns:
        key → ``(value, unit, relative_error)``; keys as in :func:`parameter_values`
        (noise σ and correlations first, then every calibration value).
    """
    out: dict[str, tuple[float, str, bool]] = {}
    q_names = _names(ekf.motion, "tangent_names", ekf.tangent_dim)
    for key, value in _std_entries("Q", q_names, ekf.process_noise):
        out[key] = (value, "", ".corr[" not in key)
    for sensor, noise in ekf.measurement_noise.items():
        names = _names(ekf.sensors[sensor], "measurement_names", noise.dim)
        for key, value in _std_entries(f"R.{sensor}", names, noise):
            out[key] = (value, "", ".corr[" not in key)
    for prefix, calib in named_calibration(ekf):
        for key, value in calib.entries():
            out[f"{prefix}.{key}"] = (value, calib.unit, calib.relative_error)
    return out


def parameter_values(ekf: ExtendedKalmanFilter, learnable_only: bool = False) -> dict[str, float]:
    """The values people tune: noise standard deviations and every calibration value.

    Args:
        ekf: the filter.
        learnable_only: keep, of the calibration values, only those being learned (the
            noise σ are always listed; those held fixed end in `` (fixed)``).

    Returns:
        name → value, e.g. ``Q.std[x]``, ``R.camera.std[u]``, ``Q.corr[a,b]`` (full
        covariances), ``camera.fx``, ``stereo.baseline``, ``motion.wheelbase``,
        ``gps.lever_arm[x]``: ``<owner>.<calibration name>[<label>]`` for every value a
        model declares in its ``calibration()``.
    """
    entries = parameter_entries(ekf)
    if learnable_only:
        learned = {
            f"{prefix}.{key}"
            for prefix, calib in named_calibration(ekf)
            if calib.learnable
            for key, _ in calib.entries()
        }
        noise = {k for k in entries if k.startswith(("Q.", "R."))}
        entries = {k: v for k, v in entries.items() if k in learned | noise}
    return {k: v[0] for k, v in entries.items()}


def format_table(
    learned: Mapping[str, float],
    initial: Mapping[str, float] | None = None,
    true: Mapping[str, float] | None = None,
    units: Mapping[str, tuple[str, bool]] | None = None,
) -> str:
    """A text table parameter | true | initial | learned | error (when true is known).

    Args:
        learned, initial, true: name → value (:func:`parameter_values`).
        units: name → ``(unit, relative_error)`` (from :func:`parameter_entries`): errors
            in per cent where relative, else as a difference in the unit; without it,
            per cent except correlations.
    """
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
            else:
                unit, relative = (units or {}).get(key, ("", ".corr[" not in key))
                if relative and true[key] != 0:
                    row.append(f"{100 * (value / true[key] - 1):+.2f} %")
                else:
                    row.append(f"{value - true[key]:+.3f} {unit}".rstrip())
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


def map_rmse(result: FilterResult, truth: torch.Tensor) -> float:
    """RMSE of the active landmark means after the last step against the true map.

    Args:
        result: an EKF-SLAM result (:class:`~torchekf.slam.SlamResult`).
        truth: the true landmarks ``(N, w)``.
    """
    active = result.landmark_active[:, -1]
    err = result.landmarks[:, -1] - truth.to(result.landmarks)
    return err[active].pow(2).sum(-1).mean().sqrt().item()


def nis_ratio(result: FilterResult) -> float:
    """Σ NIS / Σ measurement scalars: 1 for a consistent filter."""
    return (result.nis.sum() / result.count.sum().clamp_min(1)).item()
