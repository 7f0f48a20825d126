"""Build filters from plain-data specs (YAML configs, exported params) and back.

A filter spec is a mapping::

    dt: 0.1                                  # optional here; required in exported params
    motion: {class: DifferentialDrive, integration: exact}
    process_noise: {std: [0.02, 0.02, 0.005], learnable: true}
    sensors:
      camera:
        model: {class: PinholeDepthCamera, intrinsics: {fx: .., fy: .., cx: .., cy: ..},
                extrinsic: {urdf: diffdrive_camera.urdf, base_link: base_link,
                            sensor_link: camera_optical_link},
                landmarks: {random: {num: 60, low: [..], high: [..], seed: 1}}}
        noise: {std: [1.5, 1.5, 0.05]}

A filter with a sensor that maps its landmarks (a landmark sensor with ``landmarks: null``
and ``num_landmarks``) is an :class:`~torchekf.slam.EKFSLAM`; its options go under
``slam: {first_estimate_jacobians}``. ``checkpoint_every: c`` (either filter; default
null) runs the unroll with a backward pass checkpointed every c steps
(:mod:`torchekf.unroll`); ``compile_step: true`` (known-map filter; default false) runs
each step through ``torch.compile`` (:class:`~torchekf.filter.ExtendedKalmanFilter`).

``class`` is a built-in name (see :data:`MOTION_MODELS`, :data:`OBSERVATION_MODELS`) or
a dotted import path ``package.module.ClassName`` of a user model, in which case the
other keys are its constructor's keyword arguments. Unknown keys are errors. A motion
model's ``base`` mapping (:class:`~torchekf.models.RandomWalkStates`) is itself a motion
spec, and a sensor whose constructor takes ``state_space`` gets the motion model's
state space (as its plain-data ``spec()``, like a config value) unless its spec sets one.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from torchekf.arguments import constructor_arguments
from torchekf.extrinsics import EXAMPLE_URDF, check_transform, extrinsic_from_urdf
from torchekf.filter import GATE_MODES, GATE_STATISTICS, ExtendedKalmanFilter, check_dt
from torchekf.models import MotionModel, ObservationModel
from torchekf.noise import covariance_from_spec
from torchekf.slam import EKFSLAM, is_mapping_sensor

__all__ = [
    "MOTION_MODELS",
    "OBSERVATION_MODELS",
    "ConfigError",
    "build_filter",
    "default_dtype",
    "filter_spec",
    "random_landmarks",
]


class ConfigError(ValueError):
    """A spec has an unknown or missing key, or a value of the wrong kind."""


def check_keys(spec: Any, path: str, allowed: set[str], required: set[str] = frozenset()):
    if not isinstance(spec, dict):
        raise ConfigError(f"{path} must be a mapping, got {type(spec).__name__}: {spec!r}")
    unknown = set(spec) - allowed
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)} in {path}; allowed: {sorted(allowed)}")
    missing = required - set(spec)
    if missing:
        raise ConfigError(f"missing key(s) {sorted(missing)} in {path}")


def _resolve_path(value: str, base_dir: Path | None) -> Path:
    """A file path: as given, else relative to ``base_dir``, else a bundled example file."""
    candidates = [Path(value)]
    if base_dir is not None:
        candidates.append(Path(base_dir) / value)
    candidates.append(EXAMPLE_URDF.parent / Path(value).name)
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"file {value!r} not found (tried {[str(c) for c in candidates]})")


def random_landmarks(num: int, low, high, seed: int = 0) -> torch.Tensor:
    """``num`` landmarks uniform in the box [low, high] (seeded).

    Args:
        num: K.
        low, high: the box corners, 3 values each (or 2 for planar landmarks).
        seed: the generator seed.

    Returns:
        ``(num, 3)`` (or ``(num, 2)``).
    """
    low_t = torch.as_tensor(low, dtype=torch.float64)
    high_t = torch.as_tensor(high, dtype=torch.float64)
    if low_t.shape not in ((2,), (3,)) or high_t.shape != low_t.shape or (high_t <= low_t).any():
        raise ConfigError(
            f"landmarks.random needs low < high, each of 3 (or 2) values; got {low}, {high}"
        )
    gen = torch.Generator().manual_seed(int(seed))
    unit = torch.rand(int(num), low_t.numel(), generator=gen, dtype=torch.float64)
    return (low_t + (high_t - low_t) * unit).to(torch.get_default_dtype())


def _landmarks(spec, path: str) -> torch.Tensor:
    if isinstance(spec, dict):
        check_keys(spec, path, {"random"}, {"random"})
        rnd = spec["random"]
        check_keys(rnd, f"{path}.random", {"num", "low", "high", "seed"}, {"num", "low", "high"})
        return random_landmarks(rnd["num"], rnd["low"], rnd["high"], rnd.get("seed", 0))
    return torch.as_tensor(spec, dtype=torch.get_default_dtype())


def _extrinsic(spec, path: str, base_dir: Path | None) -> torch.Tensor:
    if isinstance(spec, dict):
        check_keys(spec, path, {"urdf", "base_link", "sensor_link"}, {"urdf", "sensor_link"})
        urdf = _resolve_path(spec["urdf"], base_dir)
        return extrinsic_from_urdf(urdf, spec.get("base_link", "base_link"), spec["sensor_link"])
    return check_transform(spec, path)


def _from_signature(cls: type, spec: dict, path: str):
    kwargs = {k: v for k, v in spec.items() if k != "class"}
    accepted = constructor_arguments(cls)
    if accepted is not None:
        check_keys(kwargs, path, accepted)
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{path}: cannot build {cls.__name__}: {err}") from err


# The built-in models by class name: every public model class of torchekf registers
# itself (see torchekf.models.base.Model).
MOTION_MODELS: dict[str, type] = MotionModel.registry
OBSERVATION_MODELS: dict[str, type] = ObservationModel.registry


def _import_class(name: str, path: str) -> type:
    module, _, attr = name.rpartition(".")
    if not module:
        raise ConfigError(f"{path}.class {name!r} is neither built in nor a dotted import path")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"{path}.class {name!r} cannot be imported: {err}") from err


def _build_model(
    spec, path: str, registry: dict[str, type], base: type, base_dir, state_space=None
):
    """Build one model; ``state_space`` (the motion model's) is passed, as its ``spec()``,
    to a constructor that takes a ``state_space`` argument when the spec does not set one."""
    if not isinstance(spec, dict) or "class" not in spec:
        raise ConfigError(f"{path} must be a mapping with a 'class' key, got {spec!r}")
    name = spec["class"]
    cls = registry.get(name) or _import_class(name, path)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ConfigError(f"{path}.class {name!r} is not a {base.__name__}")
    spec = dict(spec)
    if isinstance(spec.get("landmarks"), dict):
        spec["landmarks"] = _landmarks(spec["landmarks"], f"{path}.landmarks")
    if isinstance(spec.get("extrinsic"), dict):
        spec["extrinsic"] = _extrinsic(spec["extrinsic"], f"{path}.extrinsic", base_dir)
    if base is MotionModel and isinstance(spec.get("base"), dict):
        spec["base"] = _build_model(spec["base"], f"{path}.base", registry, base, base_dir)
    if state_space is not None and "state_space" not in spec:
        if "state_space" in (constructor_arguments(cls) or ()):
            spec["state_space"] = state_space.spec()
    return _from_signature(cls, spec, path)


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype | None) -> Iterator[None]:
    """Temporarily set torch's default float dtype (no-op for None)."""
    previous = torch.get_default_dtype()
    if dtype is not None:
        torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def build_filter(
    spec: dict, base_dir: str | Path | None = None, dtype: torch.dtype | None = None
) -> ExtendedKalmanFilter:
    """Build an :class:`~torchekf.filter.ExtendedKalmanFilter` from a spec.

    Args:
        spec: the mapping described in the module docstring.
        base_dir: directory against which relative file paths (URDF) are resolved.
        dtype: dtype of its parameters and buffers (default: torch's default dtype).

    Returns:
        The filter.
    """
    with default_dtype(dtype):
        return _build_filter(spec, base_dir)


def _build_filter(spec: dict, base_dir: str | Path | None) -> ExtendedKalmanFilter:
    allowed = {
        "dt",
        "slam",
        "checkpoint_every",
        "compile_step",
        "motion",
        "process_noise",
        "sensors",
        "torchekf_version",
        "conventions",
        "format_version",
    }
    check_keys(spec, "filter", allowed, {"motion", "process_noise", "sensors"})
    if "dt" in spec:
        try:
            check_dt(spec["dt"])
        except (TypeError, ValueError) as err:
            raise ConfigError(f"filter.dt: {err}") from err
    base_dir = Path(base_dir) if base_dir is not None else None
    motion = _build_model(spec["motion"], "filter.motion", MOTION_MODELS, MotionModel, base_dir)
    process_noise = covariance_from_spec(
        spec["process_noise"], motion.state_space.tangent_dim, "filter.process_noise"
    )
    if not isinstance(spec["sensors"], dict) or not spec["sensors"]:
        raise ConfigError("filter.sensors must be a non-empty mapping name -> {model, noise}")
    sensors, noises, gates, modes, statistics = {}, {}, {}, {}, {}
    for name, sensor in spec["sensors"].items():
        path = f"filter.sensors.{name}"
        check_keys(
            sensor,
            path,
            {"model", "noise", "gate", "gate_mode", "gate_statistic"},
            {"model", "noise"},
        )
        model = _build_model(
            sensor["model"],
            f"{path}.model",
            OBSERVATION_MODELS,
            ObservationModel,
            base_dir,
            state_space=motion.state_space,
        )
        sensors[name] = model
        noises[name] = covariance_from_spec(sensor["noise"], model.measurement_dim, f"{path}.noise")
        if sensor.get("gate") is not None:
            gates[name] = sensor["gate"]
        for key, allowed, chosen in (
            ("gate_mode", GATE_MODES, modes),
            ("gate_statistic", GATE_STATISTICS, statistics),
        ):
            if sensor.get(key) is None:
                continue
            if sensor.get("gate") is None:
                raise ConfigError(f"{path}.{key} is given without {path}.gate (a probability)")
            if sensor[key] not in allowed:
                raise ConfigError(f"{path}.{key} must be one of {allowed}, got {sensor[key]!r}")
            chosen[name] = sensor[key]
    every = spec.get("checkpoint_every")
    if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
        raise ConfigError(f"filter.checkpoint_every must be an integer >= 1 or null, got {every!r}")
    compile_step = spec.get("compile_step", False)
    if not isinstance(compile_step, bool):
        raise ConfigError(f"filter.compile_step must be true or false, got {compile_step!r}")
    options = spec.get("slam")
    parts = (motion, process_noise, sensors, noises, gates)
    keywords = dict(gate_modes=modes, gate_statistics=statistics, checkpoint_every=every)
    if not any(is_mapping_sensor(model) for model in sensors.values()):
        if options is not None:
            raise ConfigError(
                "filter.slam is given but no sensor maps landmarks (a landmark sensor with "
                "landmarks: null and num_landmarks)"
            )
        try:
            return ExtendedKalmanFilter(*parts, **keywords, compile_step=compile_step)
        except ValueError as err:
            raise ConfigError(f"filter: {err}") from err
    if compile_step:
        raise ConfigError(
            "filter.compile_step is for the known-map filter; EKF-SLAM's step runs uncompiled"
        )
    options = {} if options is None else options
    check_keys(options, "filter.slam", {"first_estimate_jacobians"})
    try:
        return EKFSLAM(*parts, **keywords, **options)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"filter: {err}") from err


def _noise_spec(cov) -> dict:
    out = cov.spec()
    out["std"] = cov.std().detach().cpu().tolist()
    out["matrix"] = cov.matrix().detach().cpu().tolist()
    return out


def filter_spec(ekf: ExtendedKalmanFilter, dt: float | None = None) -> dict:
    """The spec of a filter with its current (e.g. learned) values, fully resolved.

    Noise entries carry both the standard deviations and the full matrices; landmarks
    and extrinsics are explicit arrays.

    Args:
        ekf: the filter.
        dt: the step length the filter was trained at (written when given).
    """
    out: dict[str, Any] = {}
    if dt is not None:
        out["dt"] = check_dt(dt)
    out["motion"] = ekf.motion.spec()
    out["process_noise"] = _noise_spec(ekf.process_noise)
    out["sensors"] = {
        name: {"model": model.spec(), "noise": _noise_spec(ekf.measurement_noise[name])}
        for name, model in ekf.sensors.items()
    }
    for name, gate in ekf.gates.items():
        out["sensors"][name]["gate"] = gate
        if ekf.gate_modes[name] != "reject":
            out["sensors"][name]["gate_mode"] = ekf.gate_modes[name]
        if ekf.gate_statistics[name] != "predicted":
            out["sensors"][name]["gate_statistic"] = ekf.gate_statistics[name]
    if ekf.checkpoint_every is not None:
        out["checkpoint_every"] = ekf.checkpoint_every
    if ekf.compile_step:
        out["compile_step"] = True
    if isinstance(ekf, EKFSLAM):
        out["slam"] = {
            "first_estimate_jacobians": ekf.first_estimate_jacobians,
        }
    return out
