"""The scenarios of the golden test: every config in ``configs/`` plus every built-in
sensor with its calibration learnable, each as ``(filter spec, simulation spec)``.

The filter spec holds the values the golden outputs were computed with; the simulation
spec (with its own, true filter) makes the fixed data. Both are plain data, so the same
scenario rebuilds through :func:`torchekf.spec.build_filter` whatever the model code.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
GOLDEN_DIR = ROOT / "tests" / "data" / "golden"

# Small data: enough steps for every sensor rate and landmark to take part.
NUM_SEQUENCES = 3
NUM_STEPS = 12


def golden_path(name: str) -> Path:
    return GOLDEN_DIR / f"{name}.safetensors"


def _small(sim: dict) -> dict:
    sim = copy.deepcopy(sim)
    sim["num_sequences"] = NUM_SEQUENCES
    sim["num_steps"] = NUM_STEPS
    sim["seed"] = 7
    return sim


def config_scenarios() -> dict[str, tuple[dict, dict]]:
    out = {}
    for path in sorted(CONFIGS.glob("*.yaml")):
        config = yaml.safe_load(path.read_text())
        out[path.stem] = (config["model"]["filter"], _small(config["data"]["simulation"]))
    return out


def _yaw_pitch_extrinsic(yaw: float, pitch: float, t: list[float]) -> list[list[float]]:
    """A robot→sensor transform with a rotation about z then y, and a translation."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]
    ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]
    rot = [[sum(rz[i][k] * ry[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    return [rot[0] + [t[0]], rot[1] + [t[1]], rot[2] + [t[2]], [0.0, 0.0, 0.0, 1.0]]


# Optical frame of a camera looking along the body x axis (z forward, x right, y down).
_OPTICAL = [
    [0.0, -1.0, 0.0, 0.05],
    [0.0, 0.0, -1.0, 0.1],
    [1.0, 0.0, 0.0, -0.2],
    [0.0, 0.0, 0.0, 1.0],
]

_LANDMARKS_AHEAD = {"random": {"num": 25, "low": [3.0, -4.0, -2.0], "high": [15.0, 4.0, 2.0]}}
_LANDMARKS_AROUND = {"random": {"num": 12, "low": [-8.0, -8.0, -0.5], "high": [8.0, 8.0, 2.0]}}
_SE3_START = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def _se3_sensors() -> dict:
    return {
        "radial": {
            "model": {
                "class": "RadialPinholeCamera",
                "landmarks": _LANDMARKS_AHEAD,
                "intrinsics": {"fx": 400.0, "fy": 410.0, "cx": 330.0, "cy": 235.0, "skew": 1.5},
                "distortion": [-0.2, 0.05],
                "extrinsic": _OPTICAL,
                "learn_skew": True,
                "learn_distortion": True,
                "depth_range": [0.3, 40.0],
            },
            "noise": {"std": [1.0, 1.2]},
        },
        "points": {
            "model": {
                "class": "LandmarkPositionSensor",
                "landmarks": _LANDMARKS_AHEAD,
                "extrinsic": _yaw_pitch_extrinsic(0.3, -0.2, [0.1, -0.05, 0.2]),
                "max_range": 12.0,
            },
            "noise": {"std": [0.05, 0.04, 0.06]},
        },
        "stereo": {
            "model": {
                "class": "StereoCamera",
                "landmarks": _LANDMARKS_AHEAD,
                "intrinsics": {"fx": 450.0, "fy": 440.0, "cx": 320.0, "cy": 240.0},
                "baseline": 0.2,
                "extrinsic": _OPTICAL,
                "depth_range": [0.3, 40.0],
            },
            "noise": {"std": [1.0, 1.0, 0.5]},
        },
    }


def _se3_scenario() -> tuple[dict, dict]:
    spec = {
        "motion": {"class": "PoseKinematics"},
        "process_noise": {"std": [0.02, 0.02, 0.03, 0.004, 0.004, 0.006]},
        "sensors": _se3_sensors(),
    }
    sim = {
        "num_sequences": NUM_SEQUENCES,
        "num_steps": NUM_STEPS,
        "dt": 0.1,
        "seed": 7,
        "controls": {"mean": [1.0, 0.0, 0.0, 0.0, 0.0, 0.1], "amplitude": [0.3] * 3 + [0.05] * 3},
        "initial_state": {"mean": _SE3_START, "spread": [0.5, 0.5, 0.2, 0.05, 0.05, 0.3]},
        "initial_std": [0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
        "filter": copy.deepcopy(spec),
    }
    return spec, sim


def _planar_scenario() -> tuple[dict, dict]:
    spec = {
        "motion": {
            "class": "DifferentialDrive",
            "control": "wheel_speeds",
            "axle_length": 0.45,
            "learn_axle_length": True,
        },
        "process_noise": {"std": [0.02, 0.02, 0.01]},
        "sensors": {
            "range": {
                "model": {
                    "class": "RangeSensor",
                    "landmarks": _LANDMARKS_AROUND,
                    "sensor_offset": [0.2, -0.1],
                    "learn_sensor_offset": True,
                    "max_range": 10.0,
                },
                "noise": {"std": [0.05]},
            },
            "bearing": {
                "model": {
                    "class": "BearingSensor",
                    "landmarks": _LANDMARKS_AROUND,
                    "sensor_offset": [-0.1, 0.15],
                    "learn_sensor_offset": True,
                },
                "noise": {"std": [0.02]},
            },
            "lidar3d": {
                "model": {
                    "class": "RangeAzimuthElevationLidar",
                    "landmarks": _LANDMARKS_AROUND,
                    "extrinsic": _yaw_pitch_extrinsic(0.4, 0.1, [0.3, 0.0, 0.5]),
                    "max_range": 9.0,
                    "min_range": 0.5,
                },
                "noise": {"std": [0.05, 0.01, 0.01]},
            },
            "scanner": {
                "model": {
                    "class": "RangeAzimuthLidar",
                    "landmarks": {"random": {"num": 10, "low": [-8, -8, 0], "high": [8, 8, 0.1]}},
                    "extrinsic": _yaw_pitch_extrinsic(-0.5, 0.0, [0.1, 0.1, 0.3]),
                },
                "noise": {"std": [0.05, 0.01]},
            },
        },
    }
    sim = {
        "num_sequences": NUM_SEQUENCES,
        "num_steps": NUM_STEPS,
        "dt": 0.1,
        "seed": 7,
        "controls": {"mean": [0.8, 1.0], "amplitude": [0.3, 0.3]},
        "initial_state": {"low": [-2.0, -2.0, -3.0], "high": [2.0, 2.0, 3.0]},
        "initial_std": [0.1, 0.1, 0.05],
        "filter": copy.deepcopy(spec),
    }
    return spec, sim


def _pr_layout_scenario() -> tuple[dict, dict]:
    """Cameras and pose sensors on a p/R product state, with learnable lever arms."""
    sensors = _se3_sensors()
    sensors["gps"] = {
        "model": {
            "class": "PositionSensor",
            "lever_arm": [0.1, -0.2, 0.3],
            "learn_lever_arm": True,
        },
        "noise": {"std": [0.05, 0.05, 0.08]},
    }
    sensors["imu"] = {
        "model": {
            "class": "IMU",
            "lever_arm": [0.05, 0.02, -0.03],
            "learn_lever_arm": True,
            "imu_rotation": [row[:3] for row in _yaw_pitch_extrinsic(0.2, 0.1, [0, 0, 0])[:3]],
        },
        "noise": {"std": [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]},
    }
    for name in ("radial", "points", "stereo"):
        sensors[name]["model"]["landmarks"] = {
            "random": {"num": 20, "low": [-10.0, -10.0, -6.0], "high": [10.0, 10.0, -2.0]}
        }
    # A camera looking down (−z of the body): optical z = −body z.
    down = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.1], [0, 0, 0, 1.0]]
    for name in ("radial", "stereo"):
        sensors[name]["model"]["extrinsic"] = down
    spec = {
        "motion": {
            "class": "RandomWalkStates",
            "base": {
                "class": "QuadrotorDynamics",
                "mass": 1.2,
                "inertia": [0.01, 0.012, 0.02],
                "learn_mass": True,
                "learn_inertia": True,
                "acceleration_state": True,
            },
            "states": {"b_g": 3, "b_a": 3},
        },
        "process_noise": {"std": [0.01] * 6 + [0.05] * 3 + [0.01] * 6 + [2e-3] * 3 + [1e-2] * 3},
        "sensors": sensors,
    }
    mean = [0.0, 0.0, 8.0] + [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0] + [0.0] * 15
    sim = {
        "num_sequences": NUM_SEQUENCES,
        "num_steps": NUM_STEPS,
        "dt": 0.02,
        "seed": 7,
        "rates": {"gps": 5},
        "controls": {"mean": [11.77, 0.0, 0.0, 0.0], "amplitude": [1.5, 0.002, 0.002, 0.002]},
        "initial_state": {
            "mean": mean,
            "spread": [1.0] * 3
            + [0.1] * 3
            + [0.5] * 3
            + [0.05] * 3
            + [0.0] * 3
            + [0.02] * 3
            + [0.2] * 3,
        },
        "initial_std": [0.05] * 3
        + [0.01] * 3
        + [0.05] * 3
        + [0.01] * 3
        + [0.1] * 3
        + [0.002] * 3
        + [0.02] * 3,
        "filter": copy.deepcopy(spec),
    }
    return spec, sim


def _rigid_body_scenario() -> tuple[dict, dict]:
    spec = {
        "motion": {
            "class": "RigidBodyDynamics",
            "mass": 2.0,
            "inertia": [0.1, 0.2, 0.15],
            "learn_mass": True,
            "learn_inertia": True,
        },
        "process_noise": {"std": [0.01] * 6 + [0.05] * 6},
        "sensors": {"points": _se3_sensors()["points"]},
    }
    sim = {
        "num_sequences": NUM_SEQUENCES,
        "num_steps": NUM_STEPS,
        "dt": 0.05,
        "seed": 7,
        "controls": {"mean": [0.5, 0.0, 0.0, 0.0, 0.0, 0.01], "amplitude": [0.5] * 3 + [0.02] * 3},
        "initial_state": {
            "mean": _SE3_START + [1.0, 0, 0, 0, 0, 0.1],
            "spread": [0.5] * 3 + [0.05] * 3 + [0.1] * 6,
        },
        "initial_std": [0.05] * 3 + [0.01] * 3 + [0.05] * 6,
        "filter": copy.deepcopy(spec),
    }
    return spec, sim


def SCENARIOS() -> dict[str, tuple[dict, dict]]:
    out = config_scenarios()
    out["se3_all_cameras"] = _se3_scenario()
    out["planar_all_sensors"] = _planar_scenario()
    out["pr_layout_sensors"] = _pr_layout_scenario()
    out["rigid_body_points"] = _rigid_body_scenario()
    return out
