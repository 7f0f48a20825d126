"""A corpus of malformed inputs: each ends in an error of the stated type whose message
names the culprit (file / key / argument) and what was expected, before any work; the
CLI cases also leave no output file behind."""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import camera_data, camera_filter

from torchekf.checks import (
    DataError,
    ModelOutputError,
    ParamsFileError,
    check_filter_inputs,
)
from torchekf.cli import CommandError, main
from torchekf.errors import FilterDivergenceError
from torchekf.filter import ExtendedKalmanFilter, cholesky_with_jitter
from torchekf.io import export_params, load_data, load_params, save_data
from torchekf.manifolds import VectorSpace
from torchekf.models import DifferentialDrive, FunctionMotionModel, FunctionObservationModel
from torchekf.noise import DiagonalCovariance
from torchekf.spec import ConfigError, filter_spec
from training.module import EKFLearner


@dataclass
class Case:
    """``run(tmp_path)`` must raise ``error`` with every string of ``names`` in its
    message; for CLI cases nothing may appear in ``tmp_path / "out"``."""

    id: str
    run: Callable[[Path], object]
    error: type[BaseException]
    names: tuple[str, ...]


CASES: list[Case] = []


def case(id: str, error: type[BaseException], *names: str):
    def register(fn):
        CASES.append(Case(id, fn, error, names))
        return fn

    return register


def good_arrays(batch: int = 2, steps: int = 4) -> dict[str, np.ndarray]:
    data = camera_data(camera_filter(), batch=batch, steps=steps)
    return {k: v.numpy() for k, v in data.items()}


def write_npz(tmp: Path, name: str = "bad.npz", **changes) -> Path:
    arrays = {**good_arrays(), **changes}
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp / name
    np.savez(path, **arrays)
    return path


def load_bad(tmp: Path, **changes):
    return load_data(write_npz(tmp, **changes), ekf=camera_filter())


# --- data files (npz) -----------------------------------------------------------------

case("npz-missing", FileNotFoundError, "data file not found", "nothere.npz")(
    lambda t: load_data(t / "nothere.npz")
)


@case("npz-foreign-text", DataError, "notdata.npz", "not a readable npz", "zip signature")
def _(t):
    (t / "notdata.npz").write_text("timestamp x y\n0 1 2\n")
    return load_data(t / "notdata.npz")


@case("npz-truncated", DataError, "cut.npz", "truncated")
def _(t):
    good = write_npz(t, "cut.npz")
    good.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    return load_data(good)


@case("npz-single-npy", DataError, "single.npz", "single .npy array")
def _(t):
    with open(t / "single.npz", "wb") as f:
        np.save(f, np.zeros(3))
    return load_data(t / "single.npz")


@case("npz-object-array", DataError, "bad.npz", "object (pickled) array")
def _(t):
    arrays = good_arrays()
    arrays["controls"] = np.array([{"a": 1}], dtype=object)
    np.savez(t / "bad.npz", **arrays, allow_pickle=True)
    return load_data(t / "bad.npz")


for key in ("controls", "initial_mean", "initial_cov", "dt"):
    case(f"npz-lacks-{key}", DataError, "bad.npz", f"lacks the required array {key!r}")(
        lambda t, key=key: load_bad(t, **{key: None})
    )
case("npz-unknown-key", DataError, "bad.npz", "unknown array(s) ['velocity']")(
    lambda t: load_bad(t, velocity=np.zeros(2))
)
case("npz-no-measurement", DataError, "bad.npz", "no meas_<name>")(
    lambda t: load_bad(t, meas_camera=None, mask_camera=None)
)
case("npz-orphan-mask", DataError, "mask_gps", "no matching meas_gps")(
    lambda t: load_bad(t, mask_gps=np.ones((2, 4, 1), dtype=bool))
)
case("npz-integer-controls", DataError, "controls", "floating-point", "int64")(
    lambda t: load_bad(t, controls=np.ones((2, 4, 2), dtype=np.int64))
)
case("npz-integer-measurements", DataError, "meas_camera", "floating-point", "int32")(
    lambda t: load_bad(t, meas_camera=np.ones((2, 4, 12, 3), dtype=np.int32))
)
case("npz-complex-mean", DataError, "initial_mean", "floating-point", "complex")(
    lambda t: load_bad(t, initial_mean=np.zeros((2, 3), dtype=complex))
)
case("npz-string-dt", DataError, "dt", "floating-point")(lambda t: load_bad(t, dt=np.array("0.1")))
case("npz-float-mask", DataError, "mask_camera", "bool")(
    lambda t: load_bad(t, mask_camera=np.ones((2, 4, 12)))
)
case("npz-zero-dt", DataError, "bad.npz", "dt must be a finite number > 0")(
    lambda t: load_bad(t, dt=np.array(0.0))
)
case("npz-nan-dt", DataError, "bad.npz", "dt must be a finite number > 0")(
    lambda t: load_bad(t, dt=np.array(np.nan))
)
case("npz-vector-dt", DataError, "bad.npz", "dt must be a scalar")(
    lambda t: load_bad(t, dt=np.array([0.1, 0.1]))
)
case("npz-controls-2d", DataError, "controls must have shape (B, T, du)")(
    lambda t: load_bad(t, controls=np.zeros((2, 4)))
)
case("npz-meas-wrong-T", DataError, "meas_camera must have shape (B=2, T=4, K, m)")(
    lambda t: load_bad(t, meas_camera=np.zeros((2, 3, 12, 3)), mask_camera=None)
)
case("npz-mask-wrong-shape", DataError, "mask_camera must have shape (2, 4, 12)")(
    lambda t: load_bad(t, mask_camera=np.ones((2, 4, 11), dtype=bool))
)


@case("npz-B-zero", DataError, "bad.npz", "B = 0")
def _(t):
    arrays = {k: (v if k == "dt" else v[:0]) for k, v in good_arrays().items()}
    np.savez(t / "bad.npz", **arrays)
    return load_data(t / "bad.npz")


@case("npz-T-zero", DataError, "bad.npz", "T = 0")
def _(t):
    arrays = good_arrays()
    for key in ("controls", "meas_camera", "mask_camera", "states"):
        arrays[key] = arrays[key][:, :0]
    np.savez(t / "bad.npz", **arrays)
    return load_data(t / "bad.npz")


def _with(key: str, index: tuple, value: float):
    def run(t):
        arr = good_arrays()[key].copy()
        arr[index] = value
        return load_bad(t, **{key: arr})

    return run


case("npz-nan-controls", DataError, "controls must be finite", "(1, 2, 0)")(
    _with("controls", (1, 2, 0), np.nan)
)
case("npz-inf-initial-mean", DataError, "initial_mean must be finite")(
    _with("initial_mean", (0, 1), np.inf)
)
case("npz-nan-initial-cov", DataError, "initial_cov must be finite")(
    _with("initial_cov", (1, 2, 2), np.nan)
)
case("npz-asymmetric-cov", DataError, "initial_cov must be symmetric", "sequence 1", "P[0,1]")(
    _with("initial_cov", (1, 0, 1), 1e-4)
)
case("npz-indefinite-cov", DataError, "initial_cov must be positive definite", "sequence 0")(
    _with("initial_cov", (0, 2, 2), -1.0)
)
case("npz-nan-states", DataError, "states must be finite")(_with("states", (0, 3, 1), np.nan))
case("npz-states-wrong-B", DataError, "states", "B = 2")(
    lambda t: load_bad(t, states=np.zeros((3, 4, 3)))
)
case("npz-states-wrong-n", DataError, "bad.npz", "states must have shape (B=2, T=4, n=3)")(
    lambda t: load_bad(t, states=np.zeros((2, 4, 2)))
)
case("npz-initial-mean-wrong-B", DataError, "initial_mean", "B = 2")(
    lambda t: load_bad(t, initial_mean=np.zeros((1, 3)))
)
case("npz-vs-filter-K", ValueError, "measurements['camera'] must have shape (2, 4, 12, 3)")(
    lambda t: load_bad(t, meas_camera=np.zeros((2, 4, 5, 3)), mask_camera=None)
)
case("npz-vs-filter-n", ValueError, "initial_mean must have shape (2, 3)")(
    lambda t: load_bad(t, initial_mean=np.zeros((2, 4)))
)
case("npz-vs-filter-du", ValueError, "controls must have shape (*, *, 2)")(
    lambda t: load_bad(t, controls=np.zeros((2, 4, 3)))
)
case("npz-vs-filter-sensor", ValueError, "unknown sensor(s) ['lidar']")(
    lambda t: load_bad(t, meas_lidar=np.zeros((2, 4, 1, 2)), meas_camera=None, mask_camera=None)
)

# --- params files (YAML + safetensors) --------------------------------------------------


def params(t: Path) -> tuple[Path, Path]:
    return export_params(camera_filter(), t / "p.yaml", dt=0.1)


def edit_yaml(t: Path, edit: Callable[[dict], None], drop_safetensors: bool = True) -> Path:
    yaml_path, st_path = params(t)
    spec = yaml.safe_load(yaml_path.read_text())
    edit(spec)
    yaml_path.write_text(yaml.safe_dump(spec))
    if drop_safetensors:
        st_path.unlink()
    return yaml_path


case("params-missing", FileNotFoundError, "params file not found", "none.yaml")(
    lambda t: load_params(t / "none.yaml")
)


@case("params-binary", ParamsFileError, "blob.yaml", "not a text (UTF-8)")
def _(t):
    (t / "blob.yaml").write_bytes(bytes(range(256)) * 4)
    return load_params(t / "blob.yaml")


@case("params-truncated-yaml", ParamsFileError, "p.yaml", "not valid YAML")
def _(t):
    yaml_path, _ = params(t)
    text = yaml_path.read_text()
    yaml_path.write_text(text[: text.index("landmarks")] + "landmarks: [[1.0, 2.0")
    return load_params(yaml_path)


@case("params-not-a-mapping", ParamsFileError, "p.yaml", "YAML mapping", "list")
def _(t):
    (t / "p.yaml").write_text("- 1\n- 2\n")
    return load_params(t / "p.yaml")


case("params-no-dt", ParamsFileError, "p.yaml", "no 'dt'")(
    lambda t: load_params(edit_yaml(t, lambda s: s.pop("dt")))
)
case("params-unknown-key", ConfigError, "p.yaml", "unknown key(s) ['notes']")(
    lambda t: load_params(edit_yaml(t, lambda s: s.update(notes="x")))
)
case("params-unknown-class", ConfigError, "p.yaml", "filter.motion.class", "Hovercraft")(
    lambda t: load_params(edit_yaml(t, lambda s: s["motion"].update({"class": "Hovercraft"})))
)
case("params-negative-std", ParamsFileError, "p.yaml", "filter.process_noise", "min_std")(
    lambda t: load_params(edit_yaml(t, lambda s: s["process_noise"].update(std=[-0.1, 0.1, 0.1])))
)


def _full_matrix(matrix):
    def edit(spec):
        spec["process_noise"] = {"type": "full", "matrix": matrix}

    return edit


case("params-asymmetric-matrix", ParamsFileError, "p.yaml", "matrix must be symmetric")(
    lambda t: load_params(edit_yaml(t, _full_matrix([[1e-3, 1e-4, 0], [0, 1e-3, 0], [0, 0, 1e-3]])))
)
case("params-indefinite-matrix", ParamsFileError, "p.yaml", "positive definite")(
    lambda t: load_params(edit_yaml(t, _full_matrix([[1e-3, 0, 0], [0, -1e-3, 0], [0, 0, 1]])))
)
case("params-noise-dimension", ParamsFileError, "p.yaml", "process_noise", "expected 3")(
    lambda t: load_params(edit_yaml(t, lambda s: s["process_noise"].update(std=[0.1, 0.1])))
)
case("params-negative-dt", ConfigError, "p.yaml", "filter.dt")(
    lambda t: load_params(edit_yaml(t, lambda s: s.update(dt=-0.1)))
)


@case("safetensors-truncated", ParamsFileError, "p.safetensors", "truncated")
def _(t):
    yaml_path, st_path = params(t)
    st_path.write_bytes(st_path.read_bytes()[:100])
    return load_params(yaml_path)


@case("safetensors-foreign", ParamsFileError, "p.safetensors", "not a readable safetensors")
def _(t):
    yaml_path, st_path = params(t)
    st_path.write_bytes(b"PK\x03\x04 this is a zip, not safetensors" * 10)
    return load_params(yaml_path)


@case("safetensors-disagrees", ParamsFileError, "p.safetensors", "p.yaml", "at process_noise.")
def _(t):
    yaml_path = edit_yaml(t, lambda s: s["process_noise"].update(std=[0.05, 0.02, 0.01]), False)
    return load_params(yaml_path)


@case("safetensors-other-filter", ParamsFileError, "p.safetensors", "does not fit")
def _(t):
    yaml_path, st_path = params(t)
    export_params(camera_filter(num_landmarks=5), t / "other.yaml", dt=0.1)
    (t / "other.safetensors").replace(st_path)
    return load_params(yaml_path)


@case("safetensors-no-state", ParamsFileError, "p.safetensors", "no 'state.*' tensors")
def _(t):
    from safetensors.torch import save_file

    yaml_path, st_path = params(t)
    save_file({"Q": torch.eye(3)}, str(st_path))
    return load_params(yaml_path)


# --- checkpoints (torchekf export --checkpoint) ----------------------------------------


def fake_checkpoint(t: Path, **changes) -> Path:
    """The keys `torchekf export` reads from a Lightning checkpoint of an EKFLearner."""
    ekf = camera_filter()
    ckpt = {
        "state_dict": {f"ekf.{k}": v for k, v in ekf.state_dict().items()},
        "hyper_parameters": {"filter": filter_spec(ekf), "dtype": "float64"},
        "torchekf_dt": 0.1,
        **changes,
    }
    ckpt = {k: v for k, v in ckpt.items() if v is not None}
    torch.save(ckpt, t / "run.ckpt")
    return t / "run.ckpt"


def export_ckpt(t: Path, path: Path, *extra: str):
    return main(
        ["export", "--checkpoint", str(path), "--output", str(t / "out" / "p.yaml"), *extra]
    )


case("ckpt-missing", CommandError, "checkpoint not found", "gone.ckpt")(
    lambda t: export_ckpt(t, t / "gone.ckpt")
)


@case("ckpt-foreign", CommandError, "noise.ckpt", "not a readable checkpoint")
def _(t):
    (t / "noise.ckpt").write_bytes(np.random.default_rng(0).bytes(4096))
    return export_ckpt(t, t / "noise.ckpt")


@case("ckpt-truncated", CommandError, "run.ckpt", "truncated")
def _(t):
    path = fake_checkpoint(t)
    path.write_bytes(path.read_bytes()[:-500])
    return export_ckpt(t, path)


@case("ckpt-plain-dict", CommandError, "plain.ckpt", "no 'state_dict'")
def _(t):
    torch.save({"weights": torch.zeros(3)}, t / "plain.ckpt")
    return export_ckpt(t, t / "plain.ckpt")


case("ckpt-no-filter", CommandError, "run.ckpt", "no 'filter' hyper-parameter")(
    lambda t: export_ckpt(t, fake_checkpoint(t, hyper_parameters={"lr": 1.0}))
)


@case("ckpt-state-mismatch", CommandError, "run.ckpt", "does not fit its filter")
def _(t):
    other = camera_filter(num_landmarks=5).state_dict()
    path = fake_checkpoint(t, state_dict={f"ekf.{k}": v for k, v in other.items()})
    return export_ckpt(t, path)


case("ckpt-no-dt", CommandError, "run.ckpt", "does not record dt", "--dt")(
    lambda t: export_ckpt(t, fake_checkpoint(t, torchekf_dt=None))
)
case("ckpt-unknown-dtype", CommandError, "run.ckpt", "dtype 'float16'")(
    lambda t: export_ckpt(
        t,
        fake_checkpoint(
            t, hyper_parameters={"filter": filter_spec(camera_filter()), "dtype": "float16"}
        ),
    )
)

# --- configs ----------------------------------------------------------------------------


@case("config-no-simulation", CommandError, "cfg.yaml", "no data.simulation section")
def _(t):
    (t / "cfg.yaml").write_text(yaml.safe_dump({"data": {"path": "x.npz"}}))
    return main(["simulate", "--config", str(t / "cfg.yaml"), "--output", str(t / "out/d.npz")])


@case("config-broken-yaml", CommandError, "cfg.yaml", "not valid YAML")
def _(t):
    (t / "cfg.yaml").write_text("data: {simulation: [1, 2\n")
    return main(["simulate", "--config", str(t / "cfg.yaml"), "--output", str(t / "out/d.npz")])


def learner(**kw):
    return EKFLearner(filter=filter_spec(camera_filter()), **kw)


case("config-export-format", ConfigError, "export_formats", "'kml'", "camera_info")(
    lambda t: learner(export_formats=["opencv", "kml"])
)
case("config-consistency-level", ConfigError, "consistency_level", "(0, 1)")(
    lambda t: learner(consistency_level=95)
)
case("config-optimizer", ConfigError, "optimizer.name", "'sgd'")(
    lambda t: learner(optimizer={"name": "sgd"})
)
case("config-loss", ConfigError, "loss must be one of", "'mae'")(lambda t: learner(loss="mae"))
case("config-optimizer-key", ConfigError, "unknown key(s) ['momentum']")(
    lambda t: learner(optimizer={"name": "adam", "momentum": 0.9})
)
case("config-line-search", ConfigError, "optimizer.line_search", "'wolfe'", "approximate_wolfe")(
    lambda t: learner(optimizer={"name": "lbfgs", "line_search": "wolfe"})
)
case("config-gate-from-epoch", ConfigError, "gate_from_epoch", "'soon'", "'converged'")(
    lambda t: learner(gate_from_epoch="soon")
)
case("config-gate-converged-adam", ConfigError, "gate_from_epoch: converged", "lbfgs")(
    lambda t: learner(gate_from_epoch="converged", optimizer={"name": "adam"})
)
case("config-checkpoint-every", ConfigError, "filter.checkpoint_every", "0")(
    lambda t: EKFLearner(filter={**filter_spec(camera_filter()), "checkpoint_every": 0})
)

# --- API calls: filter inputs checked before filtering ----------------------------------


def api(**changes):
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=4)
    args = {
        "controls": data["controls"],
        "measurements": {"camera": data["meas_camera"]},
        "initial_mean": data["initial_mean"],
        "initial_cov": data["initial_cov"],
        "masks": {"camera": data["mask_camera"]},
        "dt": 0.1,
    }
    args.update(changes)
    return check_filter_inputs(ekf, **args)


def _data():
    return camera_data(camera_filter(), batch=2, steps=4)


case("api-integer-controls", DataError, "controls", "floating-point", "torch.int64")(
    lambda t: api(controls=_data()["controls"].long())
)
case("api-float32-vs-float64", DataError, "controls", "torch.float32", "torch.float64")(
    lambda t: api(controls=_data()["controls"].float())
)
case("api-device", DataError, "initial_mean", "device meta", "cpu")(
    lambda t: api(initial_mean=torch.empty(2, 3, device="meta"))
)
case("api-list-measurement", DataError, "measurements['camera']", "torch.Tensor", "list")(
    lambda t: api(measurements={"camera": [[1.0, 2.0]]})
)
case("api-mask-int", DataError, "masks['camera']", "bool")(
    lambda t: api(masks={"camera": _data()["mask_camera"].int()})
)
case("api-B-zero", DataError, "controls", "B ≥ 1")(
    lambda t: api(
        controls=torch.zeros(0, 4, 2),
        measurements={"camera": torch.zeros(0, 4, 12, 3)},
        initial_mean=torch.zeros(0, 3),
        initial_cov=torch.zeros(0, 3, 3),
        masks=None,
    )
)
case("api-T-zero", DataError, "controls", "T ≥ 1")(
    lambda t: api(
        controls=torch.zeros(2, 0, 2), measurements={"camera": torch.zeros(2, 0, 12, 3)}, masks=None
    )
)


def _changed(key: str, index: tuple, value: float):
    def run(t):
        data = _data()
        source = {"controls": "controls", "initial_cov": "initial_cov"}[key]
        tensor = data[source].clone()
        tensor[index] = value
        return api(**{key: tensor})

    return run


case("api-nan-controls", DataError, "controls must be finite", "(0, 3, 1)")(
    _changed("controls", (0, 3, 1), math.nan)
)
case("api-asymmetric-cov", DataError, "initial_cov must be symmetric", "P[2,0]")(
    _changed("initial_cov", (0, 2, 0), 1e-3)
)
case("api-bad-dt", DataError, "dt", "finite number > 0")(lambda t: api(dt=-0.1))


def user_filter(motion_out: int = 3, sensor_out: tuple[int, int] = (1, 1)):
    def step(x, u, dt):
        out = x + dt * torch.stack((u[0] * torch.cos(x[2]), u[0] * torch.sin(x[2]), u[1]))
        return out[:motion_out] if motion_out <= 3 else torch.cat((out, out))[:motion_out]

    def compass(x):
        return x[2].expand(*sensor_out)

    space = VectorSpace(3, angle_indices=(2,))
    return ExtendedKalmanFilter(
        FunctionMotionModel(step, 3, 2, space),
        DiagonalCovariance([0.1, 0.1, 0.1]),
        {"compass": FunctionObservationModel(compass, space, VectorSpace(1))},
        {"compass": DiagonalCovariance([0.1])},
    )


def user_api(ekf, batch: int = 2):
    return check_filter_inputs(
        ekf,
        torch.zeros(batch, 4, 2),
        {"compass": torch.zeros(batch, 4, 1, 1)},
        torch.zeros(batch, 3),
        torch.eye(3).expand(batch, 3, 3),
        dt=0.1,
    )


case("api-user-sensor-shape", ModelOutputError, "sensor 'compass'", "(B=2, K=1, m=1)", "(2, 1, 2)")(
    lambda t: user_api(user_filter(sensor_out=(1, 2)))
)
case("api-user-motion-shape", ModelOutputError, "motion model", "(B=2, n=3)", "(2, 2)")(
    lambda t: user_api(user_filter(motion_out=2))
)
# The models' shapes are checked on the first two sequences: the message says so.
case("api-user-sensor-shape-many", ModelOutputError, "(B=2, K=1, m=1)", "first 2 of 5 sequences")(
    lambda t: user_api(user_filter(sensor_out=(1, 2)), batch=5)
)

# --- CLI: errors before work, no partial output -----------------------------------------


def cli_data(t: Path, **changes) -> Path:
    return write_npz(t, "d.npz", **changes)


def cli_params(t: Path, dt: float = 0.1) -> Path:
    return export_params(camera_filter(), t / "p.yaml", dt=dt)[0]


case("cli-filter-bad-data", CommandError, "d.npz", "initial_cov must be symmetric")(
    lambda t: main(
        [
            "filter",
            "--params",
            str(cli_params(t)),
            "--input",
            str(cli_data(t, initial_cov=np.array([[[1, 1e-3, 0], [0, 1, 0], [0, 0, 1.0]]] * 2))),
            "--output",
            str(t / "out" / "est.npz"),
            "--quiet",
        ]
    )
)
case("cli-filter-dt-mismatch", CommandError, "d.npz", "learned at dt = 0.05")(
    lambda t: main(
        [
            "filter",
            "--params",
            str(cli_params(t, 0.05)),
            "--input",
            str(cli_data(t)),
            "--output",
            str(t / "out" / "est.npz"),
            "--quiet",
        ]
    )
)
case("cli-filter-negative-batch", CommandError, "--batch-size must be >= 0")(
    lambda t: main(
        [
            "filter",
            "--params",
            str(cli_params(t)),
            "--input",
            str(cli_data(t)),
            "--output",
            str(t / "out" / "est.npz"),
            "--batch-size",
            "-1",
        ]
    )
)
case("cli-check-bad-data", CommandError, "d.npz", "controls must be finite")(
    lambda t: main(
        [
            "check",
            "--params",
            str(cli_params(t)),
            "--input",
            str(cli_data(t, controls=np.full((2, 4, 2), np.nan))),
        ]
    )
)
case("cli-plot-bad-sequence", CommandError, "sequence 7 out of range", "2 sequences")(
    lambda t: main(
        [
            "plot",
            "--params",
            str(cli_params(t)),
            "--input",
            str(cli_data(t)),
            "--output-dir",
            str(t / "out"),
            "--sequence",
            "7",
        ]
    )
)
case("cli-export-tum-sequence", CommandError, "--sequence [5]", "2 sequences")(
    lambda t: main(
        [
            "export",
            "--params",
            str(cli_params(t)),
            "--format",
            "opencv",
            "tum",
            "--input",
            str(cli_data(t)),
            "--output-dir",
            str(t / "out"),
            "--sequence",
            "0",
            "5",
        ]
    )
)
case("cli-export-unknown-format", CommandError, "--format ['kml']")(
    lambda t: main(
        [
            "export",
            "--params",
            str(cli_params(t)),
            "--format",
            "kml",
            "--output-dir",
            str(t / "out"),
        ]
    )
)
case("cli-export-no-camera", CommandError, "format camera_info", "no camera")(
    lambda t: main(
        [
            "export",
            "--params",
            str(_no_camera_params(t)),
            "--format",
            "robot_localization",
            "camera_info",
            "--output-dir",
            str(t / "out"),
        ]
    )
)
case("cli-export-two-sources", CommandError, "exactly one of --checkpoint and --params")(
    lambda t: main(
        [
            "export",
            "--params",
            str(cli_params(t)),
            "--checkpoint",
            "x.ckpt",
            "--output",
            str(t / "out" / "p.yaml"),
        ]
    )
)


def _no_camera_params(t: Path) -> Path:
    from torchekf.frames import PLANAR_POSE
    from torchekf.models import LinearObservation

    ekf = ExtendedKalmanFilter(
        DifferentialDrive(),
        DiagonalCovariance([0.1, 0.1, 0.1]),
        {"gps": LinearObservation([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], state_space=PLANAR_POSE)},
        {"gps": DiagonalCovariance([0.3, 0.3])},
    )
    return export_params(ekf, t / "gps.yaml", dt=0.1)[0]


@pytest.mark.parametrize("c", CASES, ids=lambda c: c.id)
def test_bad_input(c: Case, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(c.error) as err:
        c.run(tmp_path)
    message = str(err.value)
    for name in c.names:
        assert name in message, f"{name!r} not in {message!r}"
    if out.exists():
        assert not list(out.rglob("*")), f"partial output left: {list(out.rglob('*'))}"


def test_the_corpus_is_large():
    assert len(CASES) >= 60


def test_output_written_only_on_success(tmp_path):
    """The staging itself: a failure while writing leaves neither the file nor a temp."""
    from torchekf.checks import staged_outputs

    target = tmp_path / "a.npz"
    with pytest.raises(RuntimeError), staged_outputs([target]) as (tmp,):
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []
    save_data(tmp_path / "ok.npz", _data())
    assert [p.name for p in tmp_path.iterdir()] == ["ok.npz"]


# --- the filter core: a run that loses definiteness midway --------------------------------


def _blow_up_filter(checkpoint_every: int | None = None) -> ExtendedKalmanFilter:
    """x⁺ = (1 + 1e200 u) x: a step with u = 1 overflows P (F² = 1e400) to inf; with
    u = 0 the sequence stays well behaved."""
    space = VectorSpace(1)
    return ExtendedKalmanFilter(
        FunctionMotionModel(lambda x, u, dt: (1.0 + 1e200 * u) * x, 1, 1, space),
        DiagonalCovariance([1.0]),
        {"pos": FunctionObservationModel(lambda x: x[None], space, VectorSpace(1))},
        {"pos": DiagonalCovariance([1.0])},
        checkpoint_every=checkpoint_every,
    )


@pytest.mark.parametrize("checkpoint_every, compiled", [(None, False), (2, False), (None, True)])
def test_loss_of_definiteness_names_step_sequence_sensor_and_cause(checkpoint_every, compiled):
    """The lean step lets the failed factor through as NaN; the run is then redone on
    the checked path, which names where it failed. With ``compile_step`` this model's
    torch.func Jacobian is not compiled: a warning says so and the step runs eager."""
    ekf = _blow_up_filter(checkpoint_every)
    ekf.compile_step = compiled
    controls = torch.zeros(3, 5, 1)
    controls[1, 1:] = 1.0  # sequence 1 diverges from step 1 on
    initial_mean = torch.ones(3, 1, requires_grad=True)
    warns = pytest.warns(UserWarning, match="compile_step: .* Jacobians from torch.func")
    with pytest.raises(torch.linalg.LinAlgError) as err, warns if compiled else nullcontext():
        ekf(
            controls,
            {"pos": torch.zeros(3, 5, 1, 1)},
            initial_mean,
            torch.eye(1).expand(3, 1, 1),
            0.1,
        )
    assert isinstance(err.value, FilterDivergenceError)
    assert (err.value.step, err.value.sequences, err.value.sensor) == (1, [1], "pos")
    message = str(err.value)
    assert "at step 1" in message and "sequence(s) [1]" in message and "'pos'" in message
    assert "inf/NaN" in message and "motion model" in message


def test_indefinite_finite_matrix_names_round_off():
    mat = torch.eye(2).repeat(4, 1, 1)
    mat[2] = torch.tensor([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(FilterDivergenceError) as err:
        cholesky_with_jitter(mat, "the innovation covariance S")
    assert err.value.sequences == [2] and not err.value.nonfinite
    assert str(err.value).startswith("the innovation covariance S is not positive definite")
    assert "round-off" in str(err.value) and "(B = 4)" in str(err.value)


@pytest.mark.parametrize("bad", ["T0", "int", "float32", "asymmetric"])
def test_forward_checks_its_inputs(bad):
    """The filter's forward runs torchekf.checks.check_filter_inputs itself."""
    ekf = camera_filter()
    d = _data()
    u, z, x0, p0 = d["controls"], d["meas_camera"], d["initial_mean"], d["initial_cov"]
    if bad == "T0":
        u, z = u[:, :0], z[:, :0]
    elif bad == "int":
        u = u.long()
    elif bad == "float32":
        u, z, x0, p0 = u.float(), z.float(), x0.float(), p0.float()
    else:
        p0 = p0.clone()
        p0[0, 0, 1] += 1e-3
    with pytest.raises(ValueError):
        ekf(u, {"camera": z}, x0, p0, 0.1)
