"""npz data files, params export / load round trips, and spec validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml
from helpers import CONFIG_DIR, camera_data, camera_filter
from helpers import run_camera as run

from torchekf.checks import ParamsFileError
from torchekf.io import export_params, load_data, load_params, save_data
from torchekf.spec import ConfigError, build_filter, filter_spec

CONFIG = CONFIG_DIR / "diffdrive_camera.yaml"


def test_npz_round_trip_and_nan_means_missing(tmp_path):
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=8)
    path = tmp_path / "d.npz"
    save_data(path, {k: v for k, v in data.items() if k != "mask_camera"})
    loaded = load_data(path, ekf=ekf)
    assert torch.equal(loaded["mask_camera"], data["mask_camera"])
    for key in ("controls", "initial_mean", "initial_cov", "states"):
        assert torch.equal(loaded[key], data[key])
    a, b = run(ekf, data), run(ekf, loaded)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.log_likelihood, b.log_likelihood)


def test_load_data_errors(tmp_path):
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=4)
    arrays = {k: v.numpy() for k, v in data.items()}

    def write(**changes):
        a = {**arrays, **changes}
        a = {k: v for k, v in a.items() if v is not None}
        np.savez(tmp_path / "x.npz", **a)
        return tmp_path / "x.npz"

    with pytest.raises(ValueError, match="lacks the required array 'initial_cov'"):
        load_data(write(initial_cov=None))
    with pytest.raises(ValueError, match="mask_camera must be a bool array"):
        load_data(write(mask_camera=arrays["mask_camera"].astype(float)))
    with pytest.raises(ValueError, match=r"meas_camera must have shape \(B=2, T=4, K, m\)"):
        load_data(write(meas_camera=arrays["meas_camera"][:, :3]))
    with pytest.raises(ValueError, match=r"unknown array\(s\) \['extra'\]"):
        load_data(write(extra=np.zeros(1)))
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        load_data(write(dt=np.array(0.0)))
    with pytest.raises(
        ValueError, match=r"measurements\['camera'\] must have shape \(2, 4, 12, 3\)"
    ):
        load_data(write(meas_camera=arrays["meas_camera"][:, :, :5], mask_camera=None), ekf=ekf)
    with pytest.raises(FileNotFoundError, match="data file not found"):
        load_data(tmp_path / "missing.npz")


def test_export_and_load_reproduce_the_filter(tmp_path):
    spec = yaml.safe_load(open(CONFIG))["model"]["filter"]
    ekf = build_filter(spec)
    with torch.no_grad():  # pretend it was trained
        ekf.process_noise.log_std.add_(0.123)
        ekf.sensors["camera"].intrinsics.focal_scale.add_(0.01)
        ekf.sensors["camera"].intrinsics.center_offset.sub_(0.033)
    yaml_path, st_path = export_params(ekf, tmp_path / "p.yaml", dt=0.1)
    data = camera_data(camera_filter(), batch=2, steps=10)
    data = {
        **data,
        "meas_camera": torch.full((2, 10, 60, 3), float("nan")),
        "mask_camera": torch.zeros(2, 10, 60, dtype=torch.bool),
    }
    data["meas_camera"][:, :, :5] = torch.tensor([300.0, 200.0, 4.0])
    data["mask_camera"][:, :, :5] = True
    exact, dt = load_params(yaml_path)
    assert dt == 0.1
    a, b = run(ekf, data), run(exact, data)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.cov, b.cov)
    st_path.unlink()
    from_yaml, _ = load_params(yaml_path)
    c = run(from_yaml, data)
    torch.testing.assert_close(c.mean, a.mean, rtol=0, atol=1e-10)
    torch.testing.assert_close(c.log_likelihood, a.log_likelihood, rtol=1e-12, atol=1e-10)
    saved = yaml.safe_load(yaml_path.read_text())
    q = saved["process_noise"]
    np.testing.assert_allclose(np.diag(q["matrix"]), np.square(q["std"]), rtol=1e-12)
    torch.testing.assert_close(
        torch.tensor(saved["sensors"]["camera"]["model"]["extrinsic"]),
        ekf.sensors["camera"].extrinsic,
    )
    assert saved["conventions"]["extrinsic"].startswith("p_sensor = M @ p_robot")
    assert saved["sensors"]["camera"]["model"]["intrinsics"]["fx"] == pytest.approx(577.5 * 1.01)


def test_safetensors_hold_the_matrices(tmp_path):
    from safetensors.torch import load_file

    ekf = camera_filter(full_r=True)
    _, st_path = export_params(ekf, tmp_path / "p", dt=0.05)
    tensors = load_file(str(st_path))
    torch.testing.assert_close(tensors["Q"], ekf.process_noise.matrix().detach())
    torch.testing.assert_close(
        tensors["R.camera"], ekf.measurement_noise["camera"].matrix().detach()
    )
    torch.testing.assert_close(
        tensors["std.R.camera"], ekf.measurement_noise["camera"].std().detach()
    )
    torch.testing.assert_close(
        tensors["intrinsics.camera"], ekf.sensors["camera"].intrinsics.values().detach()
    )


def test_spec_errors_name_the_key():
    spec = yaml.safe_load(open(CONFIG))["model"]["filter"]
    bad = yaml.safe_load(open(CONFIG))["model"]["filter"]
    bad["sensors"]["camera"]["model"]["focal"] = 1.0
    with pytest.raises(
        ConfigError, match=r"unknown key\(s\) \['focal'\] in filter.sensors.camera.model"
    ):
        build_filter(bad)
    with pytest.raises(ConfigError, match=r"missing key\(s\) \['process_noise'\] in filter"):
        build_filter({k: v for k, v in spec.items() if k != "process_noise"})
    with pytest.raises(
        ConfigError, match="class 'Unicycle' is neither built in nor a dotted import"
    ):
        build_filter({**spec, "motion": {"class": "Unicycle"}})
    with pytest.raises(ConfigError, match="filter.dt: dt must be a finite number > 0"):
        build_filter({**spec, "dt": 0})
    with pytest.raises(ConfigError, match="is not a MotionModel"):
        build_filter({**spec, "motion": {"class": "torchekf.models.LinearObservation"}})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['axes'\] in filter.motion"):
        build_filter({**spec, "motion": {"class": "ConstantVelocity", "axes": 2}})


def test_user_models_by_dotted_path_and_spec_round_trip():
    spec = {
        "motion": {"class": "torchekf.models.ConstantVelocity", "num_axes": 1},
        "process_noise": {"std": [0.1, 0.2]},
        "sensors": {
            "p": {
                "model": {"class": "LinearObservation", "matrix": [[1.0, 0.0]]},
                "noise": {"matrix": [[0.5]]},
            }
        },
    }
    ekf = build_filter(spec)
    again = build_filter(filter_spec(ekf, dt=0.1))
    for (ka, va), (kb, vb) in zip(ekf.state_dict().items(), again.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(va, vb, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_float32_export_loads_into_either_dtype(tmp_path, dtype):
    """A float32 filter's YAML holds values computed in float32 (σ² from log σ): read
    back in float32 or float64 the safetensors state agrees with it to float32 round-off
    (not float64's), and the loaded filter holds the exported state exactly; an edit of
    1e-4 relative to a value is still refused."""
    spec = yaml.safe_load(open(CONFIG))["model"]["filter"]
    ekf = build_filter(spec, dtype=torch.float32)
    with torch.no_grad():  # values whose float32 and float64 squares differ
        ekf.process_noise.log_std.add_(torch.tensor([0.1234567, -0.7654321, 0.3141593]))
    yaml_path, _ = export_params(ekf, tmp_path / "p.yaml", dt=0.1)
    loaded, _ = load_params(yaml_path, dtype=dtype)
    assert torch.equal(loaded.process_noise.log_std, ekf.process_noise.log_std.to(dtype))
    saved = yaml.safe_load(yaml_path.read_text())
    saved["process_noise"]["std"][0] *= 1 + 1e-4
    yaml_path.write_text(yaml.safe_dump(saved))
    with pytest.raises(ParamsFileError, match="disagrees with p.yaml at process_noise"):
        load_params(yaml_path, dtype=dtype)
