"""Files: the npz data format and the exported parameter files.

**Data (.npz)** — one file holds B sequences of T steps:

==================  ==================  =============================================
key                 shape               meaning
==================  ==================  =============================================
``controls``        (B, T, du)          u_t, applied in the prediction to step t
``meas_<name>``     (B, T, K, m)        sensor ``<name>``: K blocks (landmarks) of m
``mask_<name>``     (B, T, K) bool      optional; true where measured (NaN = missing)
``outlier_<name>``  (B, T, K) bool      optional truth: the simulator's injected outliers
``initial_mean``    (B, n)              belief at step −1
``initial_cov``     (B, n, n)           belief covariance at step −1
``dt``              ()                  step length in seconds
``states``          (B, T, n)           optional ground truth
==================  ==================  =============================================

**Params** — ``<stem>.yaml`` is a filter spec (see :mod:`torchekf.spec`) with every value
resolved and learned values in place (noise as ``std`` and full ``matrix``, the camera
extrinsic M with p_cam = M · p_robot, landmarks, intrinsics, ``dt``), and
``<stem>.safetensors`` holds the same tensors (``Q``, ``R.<name>``, ``std.*``, every
declared calibration value as ``calibration.<owner>.<name>``, derived matrices such as
``K.<camera>``, ``intrinsics.<camera>``, ``extrinsic.<sensor>``) plus the exact module
state (``state.*``). The YAML carries ``format_version``. Loading the pair
reproduces the filter bit for bit; the YAML alone reproduces it to float64 round-off.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from torchekf.checks import (
    DataError,
    ParamsFileError,
    check_data_arrays,
    check_data_values,
    check_filter_inputs,
    check_tensors_agree,
    read_npz,
    read_safetensors,
    read_yaml,
)
from torchekf.filter import ExtendedKalmanFilter, check_dt
from torchekf.report import named_calibration
from torchekf.spec import ConfigError, build_filter, filter_spec

__all__ = [
    "FORMAT_VERSION",
    "SequenceData",
    "export_params",
    "load_data",
    "load_params",
    "run_on_data",
    "save_data",
]

CONVENTIONS = {
    "time": "initial belief at step -1; step t predicts with controls[:, t], then updates",
    "extrinsic": "p_sensor = M @ p_robot (robot -> sensor), homogeneous 4x4",
    "noise": "std = sqrt(diag(matrix)); process noise in the state's tangent space",
    "angles": "radians, wrapped to (-pi, pi]",
}

SequenceData = dict[str, Tensor]

# Version 2: models declare their calibration; mounts (extrinsics, lever arms, sensor
# offsets) are one module, so module states of version 1 do not load.
FORMAT_VERSION = 2


def save_data(path: str | Path, data: Mapping[str, Tensor]) -> None:
    """Write a data dict (see the module docstring) to an ``.npz`` file."""
    arrays = {
        k: (v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v))
        for k, v in data.items()
    }
    np.savez_compressed(path, **arrays)


def run_on_data(ekf: ExtendedKalmanFilter, data: Mapping[str, Tensor], **options: Any):
    """Run ``ekf`` on a data dict of the npz format (:func:`load_data`, a simulation, or
    a collated batch of them): ``controls``, ``initial_mean``, ``initial_cov``, ``dt``
    and, per sensor, ``meas_<name>`` with its optional ``mask_<name>``.

    Args:
        ekf: the filter (an :class:`~torchekf.slam.EKFSLAM` returns its SLAM result).
        data: the arrays; ``dt`` a number or a tensor of one value per sequence, which
            must all be equal.
        **options: keyword arguments of the filter's ``forward`` (``return_innovations``,
            ``update_form``, ``initial_landmarks`` …).

    Returns:
        The filter's result (:class:`~torchekf.filter.FilterResult`).
    """
    dt = torch.as_tensor(data["dt"])
    if dt.ndim and not torch.all(dt == dt.reshape(-1)[0]):
        raise ValueError("all sequences of a batch must share one dt")
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    return ekf(
        data["controls"],
        {n: data[f"meas_{n}"] for n in sensors},
        data["initial_mean"],
        data["initial_cov"],
        dt.reshape(-1)[0].item(),
        {n: data[f"mask_{n}"] for n in sensors if f"mask_{n}" in data},
        **options,
    )


def load_data(
    path: str | Path, ekf: ExtendedKalmanFilter | None = None, dtype: torch.dtype | None = None
) -> SequenceData:
    """Read and validate an ``.npz`` data file.

    Args:
        path: the file.
        ekf: when given, check shapes against its models (du, n, K, m per sensor).
        dtype: float dtype of the tensors (default: torch's default dtype).

    Returns:
        A dict with ``controls``, ``initial_mean``, ``initial_cov``, ``dt`` (0-d),
        optional ``states``, and per sensor ``meas_<name>`` and ``mask_<name>`` (the
        mask is built when absent; NaN measurements are masked out).
    """
    path = Path(path)
    dtype = dtype or torch.get_default_dtype()
    raw = read_npz(path)
    for key in ("controls", "initial_mean", "initial_cov", "dt"):
        if key not in raw:
            raise DataError(f"{path.name} lacks the required array {key!r}; has {sorted(raw)}")
    allowed_prefix = ("meas_", "mask_", "outlier_")
    unknown = [
        k
        for k in raw
        if k not in ("controls", "initial_mean", "initial_cov", "dt", "states")
        and not k.startswith(allowed_prefix)
    ]
    if unknown:
        raise DataError(f"{path.name} has unknown array(s) {unknown}")
    check_data_arrays(raw, path)
    out: SequenceData = {}
    for key, arr in raw.items():
        if key.startswith(("mask_", "outlier_")):
            out[key] = torch.from_numpy(arr)
        else:
            out[key] = torch.from_numpy(np.asarray(arr, dtype=np.float64)).to(dtype)
    try:
        check_dt(out["dt"])
    except (TypeError, ValueError) as err:
        raise DataError(f"{path.name}: {err}") from err
    controls = out["controls"]
    if controls.ndim != 3:
        raise DataError(
            f"{path.name}: controls must have shape (B, T, du), got {tuple(controls.shape)}"
        )
    batch, steps = controls.shape[:2]
    sensors = [k[5:] for k in out if k.startswith("meas_")]
    if not sensors:
        raise DataError(f"{path.name} has no meas_<name> array")
    for name in sensors:
        z = out[f"meas_{name}"]
        if z.ndim != 4 or z.shape[:2] != (batch, steps):
            raise DataError(
                f"{path.name}: meas_{name} must have shape (B={batch}, T={steps}, K, m), "
                f"got {tuple(z.shape)}"
            )
    for key in [k for k in out if k.startswith(("mask_", "outlier_"))]:
        name = key.split("_", 1)[1]
        if name not in sensors:
            raise DataError(f"{path.name}: {key} has no matching meas_{name}")
        if out[key].shape != out[f"meas_{name}"].shape[:3]:
            raise DataError(
                f"{path.name}: {key} must have shape {tuple(out[f'meas_{name}'].shape[:3])} "
                f"(B, T, K), got {tuple(out[key].shape)}"
            )
    for name in sensors:
        present = torch.isfinite(out[f"meas_{name}"]).all(-1)
        mask = out.get(f"mask_{name}")
        out[f"mask_{name}"] = present if mask is None else mask & present
    check_data_values(out, f"{path.name}: ")
    if ekf is not None:
        check_filter_inputs(
            ekf,
            controls,
            {n: out[f"meas_{n}"] for n in sensors},
            out["initial_mean"],
            out["initial_cov"],
            {n: out[f"mask_{n}"] for n in sensors},
        )
    if "states" in out:
        n = ekf.state_dim if ekf is not None else out["initial_mean"].shape[-1]
        if out["states"].shape != (batch, steps, n):
            raise DataError(
                f"{path.name}: states must have shape (B={batch}, T={steps}, n={n}), "
                f"got {tuple(out['states'].shape)}"
            )
    return out


def _tensors_for_export(ekf: ExtendedKalmanFilter) -> dict[str, Tensor]:
    tensors = {"Q": ekf.process_noise.matrix(), "std.Q": ekf.process_noise.std()}
    for name, noise in ekf.measurement_noise.items():
        tensors[f"R.{name}"] = noise.matrix()
        tensors[f"std.R.{name}"] = noise.std()
    for prefix, model in [("motion", ekf.motion), *ekf.sensors.items()]:
        for kind, value in model.export_tensors().items():
            tensors[f"{kind}.{prefix}"] = value
    for prefix, calib in named_calibration(ekf):
        tensors[f"calibration.{prefix}.{calib.name}"] = calib.value
    for key, value in ekf.state_dict().items():
        tensors[f"state.{key}"] = value
    return {k: v.detach().cpu().clone().contiguous() for k, v in tensors.items()}


def export_params(
    ekf: ExtendedKalmanFilter, path: str | Path, dt: float, extra: Mapping[str, Any] | None = None
) -> tuple[Path, Path]:
    """Write ``<path>.yaml`` and ``<path>.safetensors`` describing the filter.

    Args:
        ekf: the (learned) filter.
        path: output path; its suffix is replaced.
        dt: the step length the filter runs at.
        extra: additional YAML entries (e.g. training metrics) under ``info``.

    Returns:
        The two paths written.
    """
    from safetensors.torch import save_file

    from torchekf import __version__

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = {
        "format_version": FORMAT_VERSION,
        "torchekf_version": __version__,
        "conventions": CONVENTIONS,
        **filter_spec(ekf, dt),
    }
    if extra:
        spec["info"] = dict(extra)
    yaml_path, st_path = path.with_suffix(".yaml"), path.with_suffix(".safetensors")
    yaml_path.write_text(yaml.safe_dump(spec, sort_keys=False))
    save_file(_tensors_for_export(ekf), str(st_path))
    return yaml_path, st_path


def load_params(
    path: str | Path, dtype: torch.dtype = torch.float64
) -> tuple[ExtendedKalmanFilter, float]:
    """Rebuild a filter from exported params.

    Args:
        path: the ``.yaml`` file (a ``.safetensors`` beside it is used for the exact state).
        dtype: dtype of the rebuilt filter.

    Returns:
        ``(filter, dt)``.
    """
    path = Path(path)
    spec = dict(read_yaml(path, "params"))
    spec.pop("info", None)
    version = spec.pop("format_version", None)
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format_version {version!r}; this torchekf reads params files of "
            f"format_version {FORMAT_VERSION} (files without one were written before the "
            "model contract of torchekf 0.2, or are not torchekf params): re-export it"
        )
    if "dt" not in spec:
        raise ParamsFileError(f"{path} has no 'dt' (the step length the params belong to)")
    try:
        ekf = build_filter(spec, base_dir=path.parent, dtype=dtype)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from err
    except (TypeError, ValueError) as err:
        raise ParamsFileError(f"{path}: {err}") from err
    st_path = path.with_suffix(".safetensors")
    if st_path.is_file():
        _load_exact_state(ekf, path, st_path)
    return ekf, check_dt(spec["dt"])


def _load_exact_state(ekf: ExtendedKalmanFilter, yaml_path: Path, st_path: Path) -> None:
    """Load the exact module state of ``st_path`` into ``ekf`` (built from the YAML),
    refusing a file that is unreadable, does not fit, or disagrees with the YAML."""
    tensors = read_safetensors(st_path)
    state = {k[len("state.") :]: v for k, v in tensors.items() if k.startswith("state.")}
    if not state:
        raise ParamsFileError(f"{st_path} has no 'state.*' tensors (not a torchekf export)")
    from_yaml = filter_spec(ekf)
    try:
        ekf.load_state_dict(state)
    except RuntimeError as err:
        raise ParamsFileError(
            f"{st_path} does not fit the filter described by {yaml_path.name}: {err}"
        ) from err
    # A float32 export's YAML holds values computed in float32 (e.g. σ² from log σ): the
    # same state read into another dtype differs from them by float32 round-off.
    exported = [v for v in state.values() if v.is_floating_point()]
    single = any(torch.finfo(v.dtype).eps > 1e-10 for v in exported)
    check_tensors_agree(from_yaml, filter_spec(ekf), yaml_path, st_path, 1e-5 if single else 1e-9)
