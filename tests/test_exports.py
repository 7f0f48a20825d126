"""Exports read back by their real consumers: OpenCV's FileStorage, a YAML parse against
the camera_calibration_parsers layout, evo's TUM reader, robot_localization's
15 × 15 layout entry by entry — each compared with values derived by hand here."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from evo.tools import file_interface
from helpers import camera_data, camera_filter

from torchekf.cli import main
from torchekf.exports import export_files
from torchekf.exports.robot_localization import DEFAULT_DIAGONAL, STATE_ORDER
from torchekf.io import export_params
from torchekf.models import RadialPinholeCamera
from torchekf.spec import build_filter, random_landmarks

CONFIGS = Path("configs")


def config_filter(name: str):
    cfg = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    return build_filter(cfg["model"]["filter"], base_dir=CONFIGS)


def learned_camera_filter():
    """The planar camera filter with non-round learned values (and a skew)."""
    ekf = camera_filter(skew=0.37)
    with torch.no_grad():
        ekf.sensors["camera"].intrinsics.focal_scale.copy_(torch.tensor([0.0123, -0.0071]))
        ekf.sensors["camera"].intrinsics.center_offset.copy_(torch.tensor([0.0213, -0.0345]))
    return ekf


def stereo_filter():
    ekf = config_filter("se3_odometry_stereo")
    with torch.no_grad():
        ekf.sensors["stereo"].log_baseline.add_(0.01)
    return ekf


def radial_filter():
    cam = RadialPinholeCamera(
        random_landmarks(5, [-2, -2, 4], [2, 2, 8]),
        {"fx": 500.5, "fy": 498.25, "cx": 321.5, "cy": 239.75},
        distortion=(-0.21, 0.043),
    )
    from torchekf.filter import ExtendedKalmanFilter
    from torchekf.models import SE3Odometry
    from torchekf.noise import DiagonalCovariance

    return ExtendedKalmanFilter(
        SE3Odometry(),
        DiagonalCovariance([0.01] * 6),
        {"cam": cam},
        {"cam": DiagonalCovariance([1.0, 1.0])},
    )


def intrinsics(ekf, name):
    fx, fy, cx, cy, s = ekf.sensors[name].intrinsics.values().tolist()
    return fx, fy, cx, cy, s


# --- OpenCV ---------------------------------------------------------------------------


def read_opencv(path: Path) -> dict:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    out = {k: fs.getNode(k) for k in fs.root().keys()}
    values = {k: (n.mat() if n.isMap() else n.real()) for k, n in out.items()}
    fs.release()
    return values


def test_opencv_filestorage_reads_the_mono_camera(tmp_path):
    ekf = learned_camera_filter()
    (path,) = export_files(ekf, ["opencv"], tmp_path, 0.1)
    assert path.name == "camera_opencv.yaml"
    got = read_opencv(path)
    fx, fy, cx, cy, s = intrinsics(ekf, "camera")
    assert (got["image_width"], got["image_height"]) == (640, 480)
    expected_k = np.array([[fx, s, cx], [0, fy, cy], [0, 0, 1]])
    np.testing.assert_array_equal(got["camera_matrix"], expected_k)  # repr round-trips
    np.testing.assert_array_equal(got["dist_coeffs"], np.zeros((1, 5)))


def test_opencv_filestorage_reads_distortion_and_the_stereo_pair(tmp_path):
    (path,) = export_files(radial_filter(), ["opencv"], tmp_path, 0.1)
    np.testing.assert_array_equal(
        read_opencv(path)["dist_coeffs"], np.array([[-0.21, 0.043, 0.0, 0.0, 0.0]])
    )
    ekf = stereo_filter()
    (path,) = export_files(ekf, ["opencv"], tmp_path, 0.1)
    got = read_opencv(path)
    fx, fy, cx, cy, s = intrinsics(ekf, "stereo")
    b = float(ekf.sensors["stereo"].baseline.detach())
    assert b == pytest.approx(0.12 * 1.1 * math.exp(0.01))
    assert got["baseline"] == b
    np.testing.assert_array_equal(got["T"], np.array([[-b], [0.0], [0.0]]))
    np.testing.assert_array_equal(got["R"], np.eye(3))
    k = np.array([[fx, s, cx], [0, fy, cy], [0, 0, 1]])
    np.testing.assert_array_equal(got["P1"], np.hstack((k, np.zeros((3, 1)))))
    np.testing.assert_allclose(
        got["P2"], np.hstack((k, np.array([[-fx * b], [0], [0]]))), rtol=1e-15
    )


# --- ROS camera_info --------------------------------------------------------------------

CAMERA_INFO_KEYS = [
    "image_width",
    "image_height",
    "camera_name",
    "camera_matrix",
    "distortion_model",
    "distortion_coefficients",
    "rectification_matrix",
    "projection_matrix",
]
MATRIX_SHAPES = {
    "camera_matrix": (3, 3),
    "distortion_coefficients": (1, 5),
    "rectification_matrix": (3, 3),
    "projection_matrix": (3, 4),
}


def read_camera_info(path: Path) -> dict:
    """Parse as camera_calibration_parsers does: these keys, {rows, cols, data} matrices."""
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == CAMERA_INFO_KEYS
    assert isinstance(doc["image_width"], int) and isinstance(doc["image_height"], int)
    assert doc["distortion_model"] == "plumb_bob"
    out = dict(doc)
    for key, shape in MATRIX_SHAPES.items():
        m = doc[key]
        assert set(m) == {"rows", "cols", "data"}
        assert (m["rows"], m["cols"]) == shape and len(m["data"]) == shape[0] * shape[1]
        out[key] = np.array(m["data"], dtype=float).reshape(shape)
    return out


def test_camera_info_mono_matches_the_layout_and_the_intrinsics(tmp_path):
    ekf = learned_camera_filter()
    (path,) = export_files(ekf, ["camera_info"], tmp_path, 0.1)
    info = read_camera_info(path)
    fx, fy, cx, cy, s = intrinsics(ekf, "camera")
    assert info["camera_name"] == "camera"
    assert (info["image_width"], info["image_height"]) == (640, 480)
    k = np.array([[fx, s, cx], [0, fy, cy], [0, 0, 1]])
    np.testing.assert_array_equal(info["camera_matrix"], k)
    np.testing.assert_array_equal(info["projection_matrix"], np.hstack((k, np.zeros((3, 1)))))
    np.testing.assert_array_equal(info["rectification_matrix"], np.eye(3))
    np.testing.assert_array_equal(info["distortion_coefficients"], np.zeros((1, 5)))


def test_camera_info_stereo_puts_the_baseline_in_the_right_projection(tmp_path):
    ekf = stereo_filter()
    paths = export_files(ekf, ["camera_info"], tmp_path, 0.1)
    assert [p.name for p in paths] == ["stereo_left.yaml", "stereo_right.yaml"]
    left, right = (read_camera_info(p) for p in paths)
    fx, fy, cx, cy, s = intrinsics(ekf, "stereo")
    b = float(ekf.sensors["stereo"].baseline.detach())
    assert (left["camera_name"], right["camera_name"]) == ("stereo_left", "stereo_right")
    np.testing.assert_array_equal(left["camera_matrix"], right["camera_matrix"])
    assert left["projection_matrix"][0, 3] == 0.0
    assert right["projection_matrix"][0, 3] == pytest.approx(-fx * b, rel=1e-15)
    # A point at depth Z projects with disparity f_x b / Z through the two P's.
    point = np.array([0.3, -0.2, 4.0, 1.0])
    ul = left["projection_matrix"] @ point
    ur = right["projection_matrix"] @ point
    disparity = ul[0] / ul[2] - ur[0] / ur[2]
    assert disparity == pytest.approx(fx * b / 4.0, rel=1e-12)
    radial = read_camera_info(export_files(radial_filter(), ["camera_info"], tmp_path, 0.1)[0])
    np.testing.assert_array_equal(radial["distortion_coefficients"], [[-0.21, 0.043, 0, 0, 0]])


def test_camera_formats_refuse_a_filter_without_a_camera(tmp_path):
    with pytest.raises(ValueError, match="format camera_info: the filter has no camera"):
        export_files(config_filter("linear_cv"), ["camera_info"], tmp_path, 0.1)
    assert not list(tmp_path.iterdir())


# --- robot_localization -----------------------------------------------------------------


def read_rl(out_dir: Path) -> tuple[dict, np.ndarray, dict]:
    params = yaml.safe_load((out_dir / "robot_localization.yaml").read_text())
    node = params["ekf_filter_node"]["ros__parameters"]
    flat = node["process_noise_covariance"]
    assert len(flat) == 225 and all(isinstance(v, float) for v in flat)
    notes = yaml.safe_load((out_dir / "robot_localization_notes.yaml").read_text())
    return node, np.array(flat).reshape(15, 15), notes


def expected_rl(q: np.ndarray, mapping: dict[int, int], dt: float) -> np.ndarray:
    """By hand: default diagonal, zero off-diagonal, Q[a, b] / dt at the mapped entries."""
    out = np.diag(DEFAULT_DIAGONAL)
    for a, i in mapping.items():
        for b, j in mapping.items():
            out[i, j] = q[a, b] / dt
    return out


def test_robot_localization_planar_entry_by_entry(tmp_path):
    ekf = learned_camera_filter()
    dt = 0.05
    export_files(ekf, ["robot_localization"], tmp_path, dt)
    node, got, notes = read_rl(tmp_path)
    assert node["frequency"] == 20.0 and node["two_d_mode"] is True
    assert node["dynamic_process_noise_covariance"] is False
    q = ekf.process_noise.matrix().detach().numpy()
    want = expected_rl(q, {0: 0, 1: 1, 2: 5}, dt)
    for i in range(15):
        for j in range(15):
            assert got[i, j] == pytest.approx(want[i, j], rel=1e-15, abs=0), (i, j)
    assert got[5, 5] == pytest.approx(0.01**2 / dt)  # σ_θ = 0.01 rad per step
    assert notes["dt"] == dt
    assert notes["undetermined"] == [s for s in STATE_ORDER if s not in ("x", "y", "yaw")]
    assert notes["sensors"]["camera"]["message"] is None


def test_robot_localization_full_q_and_the_quadrotor_sensors(tmp_path):
    ekf = stereo_filter()
    with torch.no_grad():  # correlations, so that cross entries are checked
        ekf.process_noise.unit_lower.copy_(torch.tril(torch.full((6, 6), 0.3), -1))
    export_files(ekf, ["robot_localization"], tmp_path / "se3", 0.1)
    node, got, notes = read_rl(tmp_path / "se3")
    q = ekf.process_noise.matrix().detach().numpy()
    np.testing.assert_allclose(got, expected_rl(q, {i: i for i in range(6)}, 0.1), rtol=1e-15)
    assert got[0, 5] != 0 and node["two_d_mode"] is False
    assert "identity attitude" in notes["mapped"]["rho_x"]["exactness"]

    quad = config_filter("quadrotor_imu_gps")
    export_files(quad, ["robot_localization"], tmp_path / "quad", 0.02)
    _, got, notes = read_rl(tmp_path / "quad")
    q = quad.process_noise.matrix().detach().numpy()
    np.testing.assert_allclose(got, expected_rl(q, {i: i for i in range(15)}, 0.02), rtol=1e-15)
    assert notes["undetermined"] == []
    assert notes["dropped"] == [f"b_{s}_{a}" for s in "ga" for a in "xyz"]
    imu_r = quad.measurement_noise["imu"].matrix().detach().numpy()
    imu = notes["sensors"]["imu"]
    np.testing.assert_array_equal(
        np.reshape(imu["angular_velocity_covariance"], (3, 3)), imu_r[:3, :3]
    )
    np.testing.assert_array_equal(
        np.reshape(imu["linear_acceleration_covariance"], (3, 3)), imu_r[3:, 3:]
    )
    gps = notes["sensors"]["gps"]
    pose = np.reshape(gps["pose_covariance"], (6, 6))
    np.testing.assert_array_equal(
        pose[:3, :3], quad.measurement_noise["gps"].matrix().detach().numpy()
    )
    assert not pose[3:].any() and gps["undetermined"] == ["roll", "pitch", "yaw"]


# --- TUM / evo --------------------------------------------------------------------------


def test_tum_planar_read_by_evo(tmp_path):
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=15)
    paths = export_files(ekf, ["tum"], tmp_path, 0.1, data=data, sequences=[2])
    assert [p.name for p in paths] == ["estimate_002.tum", "truth_002.tum"]
    truth = file_interface.read_tum_trajectory_file(str(paths[1]))
    states = data["states"][2].numpy()
    np.testing.assert_allclose(truth.timestamps, 0.1 * np.arange(15), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(truth.positions_xyz[:, :2], states[:, :2])
    assert not truth.positions_xyz[:, 2].any()
    # Yaw θ ↔ (w, x, y, z) = (cos θ/2, 0, 0, sin θ/2): evo's rotation matrices are R_z(θ).
    rot = np.stack([p[:3, :3] for p in truth.poses_se3])
    np.testing.assert_allclose(rot[:, 0, 0], np.cos(states[:, 2]), atol=1e-14)
    np.testing.assert_allclose(rot[:, 1, 0], np.sin(states[:, 2]), atol=1e-14)
    est = file_interface.read_tum_trajectory_file(str(paths[0]))
    result = ekf(
        data["controls"][2:],
        {"camera": data["meas_camera"][2:]},
        data["initial_mean"][2:],
        data["initial_cov"][2:],
        0.1,
        {"camera": data["mask_camera"][2:]},
    )
    np.testing.assert_array_equal(est.positions_xyz[:, :2], result.mean[0, :, :2].detach())


def test_tum_se3_read_by_evo_and_position_only_states(tmp_path):
    from torchekf.exports.tum import tum_text
    from torchekf.lie import se3
    from torchekf.models import SE3Odometry

    gen = torch.Generator().manual_seed(3)
    poses = se3.exp(torch.randn(20, 6, generator=gen))  # (T, 4, 4)
    states = poses[:, :3, :].reshape(20, 12)
    path = tmp_path / "se3.tum"
    path.write_text(tum_text(SE3Odometry(), states, 0.25))
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(np.stack(traj.poses_se3), poses.numpy(), atol=1e-12)
    np.testing.assert_allclose(traj.timestamps, 0.25 * np.arange(20))

    cv = config_filter("linear_cv")
    text = tum_text(cv.motion, torch.tensor([[1.0, 2.0, 0.5, 0.1]]), 0.1)
    assert "the quaternions are the identity" in text
    assert text.splitlines()[-1].split() == ["0.0", "1.0", "2.0", "0.0", "0.0", "0.0", "0.0", "1.0"]


# --- CLI -------------------------------------------------------------------------------


def test_cli_export_formats_from_params_and_errors_leave_nothing(tmp_path, capsys):
    ekf = learned_camera_filter()
    params, _ = export_params(ekf, tmp_path / "p.yaml", dt=0.1)
    out = tmp_path / "out"
    main(
        [
            "export",
            "--params",
            str(params),
            "--format",
            "camera_info",
            "opencv",
            "robot_localization",
            "--output-dir",
            str(out),
        ]
    )
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "camera.yaml",
        "camera_opencv.yaml",
        "robot_localization.yaml",
        "robot_localization_notes.yaml",
    ]
    fx = read_opencv(out / "camera_opencv.yaml")["camera_matrix"][0, 0]
    assert fx == pytest.approx(intrinsics(ekf, "camera")[0], rel=1e-12)
    bad = tmp_path / "bad"
    with pytest.raises(SystemExit, match="format tum needs --input"):
        main(
            [
                "export",
                "--params",
                str(params),
                "--format",
                "opencv",
                "tum",
                "--output-dir",
                str(bad),
            ]
        )
    assert not bad.exists()
