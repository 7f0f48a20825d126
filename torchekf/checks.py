"""Input validation: every malformed file or argument fails before any work, naming it.

The error classes subclass :class:`ValueError` (what the rest of the library raises for
bad values), so ``except ValueError`` still catches them:

* :class:`DataError` — a data file (npz) or filter inputs: missing / unknown arrays,
  integer or non-numeric arrays, non-finite values, an asymmetric or indefinite
  ``initial_cov``, B = 0 or T = 0, dtype or device different from the filter's.
* :class:`ParamsFileError` — a params YAML or its safetensors (or a config YAML):
  unreadable, truncated, not a mapping, tensors that disagree with the YAML.
* :class:`CheckpointError` — a file that is not a readable EKFLearner checkpoint.
* :class:`ModelOutputError` — a (user) model whose output has the wrong shape.

Each message names the file, the key or the argument and states what was expected.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from torchekf.filter import check_dt

__all__ = [
    "DataError",
    "InputTypeError",
    "ParamsFileError",
    "CheckpointError",
    "ModelOutputError",
    "SYMMETRY_RTOL",
    "read_npz",
    "check_data_arrays",
    "check_data_values",
    "read_yaml",
    "read_safetensors",
    "check_tensors_agree",
    "read_checkpoint",
    "check_filter_inputs",
    "staged_outputs",
]

# A covariance is symmetric when |P − Pᵀ| ≤ SYMMETRY_RTOL · max|P| entrywise: round-off of
# a computed matrix passes, a wrong entry does not (it is never silently symmetrised).
SYMMETRY_RTOL = 1e-10


class DataError(ValueError):
    """A data file or a filter input is malformed."""


class InputTypeError(DataError, TypeError):
    """A filter input of the wrong type or dtype (both a DataError and a TypeError)."""


class ParamsFileError(ValueError):
    """A params YAML / safetensors (or config YAML) file is unreadable or inconsistent."""


class CheckpointError(ValueError):
    """A file is not a readable EKFLearner checkpoint."""


class ModelOutputError(ValueError):
    """A model returned an output of the wrong shape."""


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, refusing pickled objects.

    Raises:
        FileNotFoundError: no such file.
        DataError: not an npz (zip) file, truncated, or holding object arrays.
    """
    if not path.is_file():
        raise FileNotFoundError(f"data file not found: {path}")
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise DataError(f"{path} is a single .npy array, not an npz file of named arrays")
    if not magic.startswith(b"PK"):
        raise DataError(
            f"{path} is not a readable npz file (foreign: it lacks the zip signature of "
            "np.savez / np.savez_compressed)"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError) as err:
        raise DataError(f"{path} is not a readable npz file (truncated or foreign): {err}") from err
    except ValueError as err:
        # numpy refuses object arrays without allow_pickle.
        raise DataError(f"{path} holds an object (pickled) array; expected numbers: {err}") from err


def check_data_arrays(raw: Mapping[str, np.ndarray], path: Path) -> None:
    """Dtypes of the raw arrays of a data file: float for values, bool for masks.

    Integer values are refused rather than converted: ticks or indices stored where
    floats belong are usually a bug in the writer.
    """
    for key, arr in raw.items():
        if key.startswith(("mask_", "outlier_")):
            if arr.dtype != np.bool_:
                raise DataError(f"{path.name}: {key} must be a bool array, got {arr.dtype}")
        elif arr.dtype.kind != "f":
            raise DataError(
                f"{path.name}: {key} must be a floating-point array (float32/float64), "
                f"got {arr.dtype}"
            )


def _check_finite(name: str, t: Tensor, where: str) -> None:
    bad = ~torch.isfinite(t)
    if bad.any():
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise DataError(f"{where}{name} must be finite, got {t[first].item()} at index {first}")


def _check_symmetric(name: str, cov: Tensor, where: str) -> None:
    scale = cov.abs().amax(dim=(-1, -2), keepdim=True).clamp_min(1e-300)
    asym = (cov - cov.mT).abs() > SYMMETRY_RTOL * scale
    if asym.any():
        b, i, j = (int(v) for v in asym.nonzero()[0])
        raise DataError(
            f"{where}{name} must be symmetric (|P − Pᵀ| ≤ {SYMMETRY_RTOL:g}·max|P|), but "
            f"sequence {b} has P[{i},{j}] = {cov[b, i, j].item()!r} and "
            f"P[{j},{i}] = {cov[b, j, i].item()!r}"
        )
    info = torch.linalg.cholesky_ex(cov).info
    if info.any():
        b = int(info.nonzero()[0])
        eig = torch.linalg.eigvalsh(cov[b]).min().item()
        raise DataError(
            f"{where}{name} must be positive definite, but sequence {b} has smallest "
            f"eigenvalue {eig:.3g}"
        )


def check_data_values(data: Mapping[str, Tensor], where: str = "") -> None:
    """Sizes and values of data-dict tensors (npz format), before any filtering.

    Checks B > 0 and T > 0, that every array has the same B (and T), finite controls,
    initial mean, initial covariance and states, and a symmetric positive-definite
    ``initial_cov``. ``where`` prefixes messages (e.g. the file name).
    """
    controls = data["controls"]
    if controls.ndim != 3:
        raise DataError(f"{where}controls must have shape (B, T, du), got {tuple(controls.shape)}")
    batch, steps = controls.shape[:2]
    if batch == 0:
        raise DataError(f"{where}controls has B = 0 sequences; expected at least one")
    if steps == 0:
        raise DataError(f"{where}controls has T = 0 steps; expected at least one")
    for key, value in data.items():
        if key == "dt":
            continue
        if value.ndim == 0 or value.shape[0] != batch:
            raise DataError(
                f"{where}{key} has shape {tuple(value.shape)}: expected B = {batch} sequences "
                "first, as in controls"
            )
        if key.startswith(("meas_", "mask_")) or key == "states":
            if value.ndim < 2 or value.shape[1] != steps:
                raise DataError(
                    f"{where}{key} has shape {tuple(value.shape)}: expected T = {steps} steps "
                    "second, as in controls"
                )
    for key in ("controls", "initial_mean", "initial_cov", "states"):
        if key in data:
            _check_finite(key, data[key], where)
    cov = data["initial_cov"]
    if cov.ndim != 3 or cov.shape[-1] != cov.shape[-2]:
        raise DataError(f"{where}initial_cov must have shape (B, d, d), got {tuple(cov.shape)}")
    _check_symmetric("initial_cov", cov, where)


def read_yaml(path: Path, what: str) -> dict[str, Any]:
    """A YAML file that must hold a mapping (a ``what``: params, config).

    Raises:
        FileNotFoundError: no such file.
        ParamsFileError: not UTF-8 text, a YAML syntax error (with its line), or not a
            mapping.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ParamsFileError(f"{path} is not a text (UTF-8) {what} YAML file: {err}") from err
    try:
        spec = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ParamsFileError(f"{path} is not valid YAML (truncated or foreign): {err}") from err
    if not isinstance(spec, dict):
        raise ParamsFileError(
            f"{path} must hold a YAML mapping ({what}), got {type(spec).__name__}"
        )
    return spec


def read_safetensors(path: Path) -> dict[str, Tensor]:
    """All tensors of a safetensors file.

    Raises:
        ParamsFileError: truncated, foreign or otherwise unreadable.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise ParamsFileError(
            f"{path} is not a readable safetensors file (truncated or foreign): {err}"
        ) from err


def _flat_numbers(value: Any, prefix: str) -> Iterator[tuple[str, Any]]:
    if isinstance(value, Mapping):
        for k, v in value.items():
            yield from _flat_numbers(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _flat_numbers(v, f"{prefix}[{i}]")
    else:
        yield prefix, value


def check_tensors_agree(
    from_yaml: Mapping[str, Any],
    from_tensors: Mapping[str, Any],
    yaml_path: Path,
    st_path: Path,
    rtol: float = 1e-9,
) -> None:
    """Two plain-data specs of one filter (from the YAML and after loading the
    safetensors state) agree: same keys, numbers equal to ``rtol`` relative.

    The YAML and the safetensors of one export hold the same values up to the round-off
    of their parameterisations (e.g. log σ) in the dtype the filter was exported in
    (``rtol`` = 1e-9 for float64; :func:`torchekf.io.load_params` passes 1e-5 for a
    float32 export, whose YAML values were computed in float32); anything larger means
    one of the two files was edited or belongs to another export, and neither is
    preferred.

    Raises:
        ParamsFileError: naming the first entry that differs.
    """
    a, b = dict(_flat_numbers(from_yaml, "")), dict(_flat_numbers(from_tensors, ""))
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, (int, float)) and isinstance(vb, (int, float)):
            if not abs(va - vb) <= rtol * max(abs(va), abs(vb), 1e-12):
                raise ParamsFileError(
                    f"{st_path.name} disagrees with {yaml_path.name} at {key}: {vb!r} in the "
                    f"safetensors, {va!r} in the YAML; re-export both or delete the "
                    "safetensors to use the YAML alone"
                )
        elif va != vb:
            raise ParamsFileError(
                f"{st_path.name} disagrees with {yaml_path.name} at {key}: {vb!r} vs {va!r}"
            )


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A Lightning checkpoint of an EKFLearner (``hyper_parameters.filter`` and
    ``state_dict``).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: unreadable (truncated, foreign) or not an EKFLearner checkpoint.
    """
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch.load raises many types on foreign bytes
        raise CheckpointError(
            f"{path} is not a readable checkpoint (truncated or foreign): "
            f"{type(err).__name__}: {err}"
        ) from err
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint: it has no 'state_dict'")
    hparams = ckpt.get("hyper_parameters") or {}
    if not isinstance(hparams, dict) or "filter" not in hparams:
        raise CheckpointError(
            f"{path} has no 'filter' hyper-parameter (not an EKFLearner checkpoint)"
        )
    return ckpt


def _filter_dtype_device(ekf: torch.nn.Module) -> tuple[torch.dtype, torch.device]:
    for t in [*ekf.parameters(), *ekf.buffers()]:
        if torch.is_floating_point(t):
            return t.dtype, t.device
    return torch.get_default_dtype(), torch.device("cpu")


def check_filter_inputs(
    ekf,
    controls: Tensor,
    measurements: Mapping[str, Tensor],
    initial_mean: Tensor,
    initial_cov: Tensor,
    masks: Mapping[str, Tensor] | None = None,
    dt: float | None = None,
) -> None:
    """Everything about filter inputs that can be known before filtering.

    Tensor types, dtypes (floating, and the filter's), devices (the filter's), shapes
    (``ekf.validate_inputs``), B > 0, T > 0, finite values, a symmetric positive-definite
    ``initial_cov``, and the output shapes of the models at the initial mean (a user model
    returning the wrong shape is named here, not deep inside the time loop).

    Args:
        ekf: the :class:`~torchekf.filter.ExtendedKalmanFilter`.
        controls: ``(B, T, du)``.
        measurements: sensor → ``(B, T, K, m)``.
        initial_mean: ``(B, n)``.
        initial_cov: ``(B, d, d)``.
        masks: sensor → bool ``(B, T, K)``.
        dt: step length (checked when given).

    Raises:
        DataError, ModelOutputError, or the ``ValueError`` of ``ekf.validate_inputs``.
    """
    dtype, device = _filter_dtype_device(ekf)
    named: list[tuple[str, Any]] = [
        ("controls", controls),
        ("initial_mean", initial_mean),
        ("initial_cov", initial_cov),
        *((f"measurements[{n!r}]", z) for n, z in measurements.items()),
    ]
    for name, t in named:
        if not isinstance(t, Tensor):
            raise InputTypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not torch.is_floating_point(t):
            raise InputTypeError(
                f"{name} must be a floating-point tensor (the filter's dtype is {dtype}), "
                f"got {t.dtype}"
            )
        if t.dtype != dtype:
            raise InputTypeError(
                f"{name} has dtype {t.dtype} but the filter's parameters are {dtype}; "
                f"convert one of them (e.g. tensor.to({dtype}))"
            )
        if t.device != device:
            raise DataError(
                f"{name} is on device {t.device} but the filter is on {device}; move one of them"
            )
    for name, m in (masks or {}).items():
        if not isinstance(m, Tensor) or m.dtype != torch.bool:
            got = m.dtype if isinstance(m, Tensor) else type(m).__name__
            raise InputTypeError(f"masks[{name!r}] must be a bool tensor, got {got}")
        if m.device != device:
            raise DataError(
                f"masks[{name!r}] is on device {m.device} but the filter is on {device}"
            )
    if dt is not None:
        try:
            check_dt(dt)
        except (TypeError, ValueError) as err:
            raise DataError(f"dt: {err}") from err
    if controls.ndim == 3 and (controls.shape[0] == 0 or controls.shape[1] == 0):
        raise DataError(
            f"controls has shape {tuple(controls.shape)}: expected B ≥ 1 sequences and T ≥ 1 steps"
        )
    ekf.validate_inputs(controls, measurements, initial_mean, initial_cov, masks)
    _check_finite("controls", controls, "")
    _check_finite("initial_mean", initial_mean, "")
    _check_finite("initial_cov", initial_cov, "")
    _check_symmetric("initial_cov", initial_cov, "")
    _check_model_outputs(ekf, initial_mean, controls[:, 0], 1.0 if dt is None else float(dt))


def _check_model_outputs(ekf, mean: Tensor, control: Tensor, dt: float) -> None:
    """Evaluate every model once at the initial means of the first two sequences and
    compare output shapes: two show how a model handles the batch dimension (one could
    hide a dimension it squeezes away), at a fraction of the cost of all B."""
    where = f" (evaluated on the first 2 of {mean.shape[0]} sequences)" if len(mean) > 2 else ""
    mean, control = mean[:2], control[:2]
    batch, n = mean.shape
    motion = ekf.motion
    label = f"motion model {type(motion).__name__}"
    with torch.no_grad():
        try:
            nxt = motion(mean, control, dt)
        except Exception as err:
            raise ModelOutputError(
                f"{label} failed on the initial mean (B={batch}, n={n}){where}: "
                f"{type(err).__name__}: {err}"
            ) from err
        if not isinstance(nxt, Tensor) or tuple(nxt.shape) != (batch, n):
            got = tuple(nxt.shape) if isinstance(nxt, Tensor) else type(nxt).__name__
            raise ModelOutputError(
                f"{label} must return the next state (B={batch}, n={n}), got {got}{where}"
            )
        for name, model in ekf.sensors.items():
            if getattr(model, "landmarks", ()) is None:
                continue  # no map: its landmarks are (SLAM) state slots, not evaluable alone
            k, m = model.num_landmarks, model.measurement_dim
            label = f"sensor {name!r} ({type(model).__name__})"
            try:
                z = model(mean)
            except Exception as err:
                raise ModelOutputError(
                    f"{label} failed on the initial mean (B={batch}, n={n}){where}: "
                    f"{type(err).__name__}: {err}"
                ) from err
            if not isinstance(z, Tensor) or tuple(z.shape) != (batch, k, m):
                got = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
                raise ModelOutputError(
                    f"{label} must return (B={batch}, K={k}, m={m}) predicted measurements, "
                    f"got {got}{where}"
                )


@contextlib.contextmanager
def staged_outputs(paths: Sequence[Path]) -> Iterator[list[Path]]:
    """Write to temporary files beside ``paths``, renamed onto them only on success.

    A failure anywhere inside the block removes the temporary files, so no partial or
    half-written output is left behind. The temporaries keep the final suffix (numpy
    and others append one otherwise).

    Yields:
        The temporary paths, in the order of ``paths``.
    """
    finals = [Path(p) for p in paths]
    temps = [p.with_name(f".{p.stem}.partial-{os.getpid()}{p.suffix}") for p in finals]
    for p in finals:
        p.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield temps
        for tmp, final in zip(temps, finals):
            if tmp.exists():
                os.replace(tmp, final)
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
