"""robot_localization (``ekf_node`` / ``ukf_node``): the learned Q as its 15×15
``process_noise_covariance``, and the sensor covariances its input messages carry.

**Conversion.** robot_localization predicts over the time δ since its last update as
P ← J P Jᵀ + δ · Q_rl, i.e. its ``process_noise_covariance`` is a covariance *per
second*. Our Q is the covariance added per step of length dt, so

    Q_rl[i, j] = Q[a, b] / dt

for our tangent coordinates a, b mapped onto robot_localization's state order
(x y z roll pitch yaw vx vy vz vroll vpitch vyaw ax ay az). This holds when the node
runs at ``frequency`` = 1/dt (written into the file) with ``dynamic_process_noise_covariance``
off; at another rate δ the per-step noise becomes δ · Q_rl.

**Mapping** of our tangent names (the motion model's ``tangent_names``):

=====================  =======================  ===========================================
ours                   robot_localization       exactness
=====================  =======================  ===========================================
x, y, theta (planar)   x, y, yaw                exact (world-frame pose, additive)
p_*, px, py, pz        x, y, z                  exact (world-frame position)
rho_* (SE(3))          x, y, z                  body-frame error: equal at identity attitude
phi_* (SO(3))          roll, pitch, yaw         body rotation vector: equal at level attitude
v_*, vx, vy, vz        vx, vy, vz               ours world frame, theirs body frame:
                                                equal at identity attitude
omega_*                vroll, vpitch, vyaw      exact (body rates)
a_*                    ax, ay, az               ours world frame, theirs body frame
=====================  =======================  ===========================================

Tangent coordinates without a counterpart (biases, …) are dropped and listed. Entries
of Q_rl that our model does not determine keep robot_localization's default diagonal
value (:data:`DEFAULT_DIAGONAL`) with zero correlations; the notes file lists each one.

**Sensors.** robot_localization reads measurement covariances from the messages, so
each learned R is written as the message field it belongs in: an IMU's
``angular_velocity_covariance`` and ``linear_acceleration_covariance``; a position
sensor's (GPS, or a linear sensor that picks position states) ``pose.covariance`` x/y/z
block. Landmark sensors (cameras, lidars, range/bearing) are no robot_localization
input; they are listed as such.

Two files: ``robot_localization.yaml`` (a ROS 2 parameter file, loadable as is) and
``robot_localization_notes.yaml`` (dt, the conversion, determined / undetermined
entries, sensor covariances).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from torchekf.trajectory import pose_layout

__all__ = [
    "STATE_ORDER",
    "DEFAULT_DIAGONAL",
    "process_noise_covariance",
    "sensor_covariances",
    "robot_localization_files",
]

STATE_ORDER = (
    "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz",
    "vroll", "vpitch", "vyaw", "ax", "ay", "az",
)  # fmt: skip
# robot_localization's default process_noise_covariance diagonal (its template config).
DEFAULT_DIAGONAL = (
    0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04,
    0.01, 0.01, 0.02, 0.01, 0.01, 0.015,
)  # fmt: skip

_NAME_MAP = {
    "x": ("x", "exact"),
    "y": ("y", "exact"),
    "theta": ("yaw", "exact"),
    **{f"p_{a}": (a, "exact") for a in "xyz"},
    **{f"p{a}": (a, "exact") for a in "xyz"},
    **{f"rho_{a}": (a, "body-frame error: equal at identity attitude") for a in "xyz"},
    **{
        f"phi_{a}": (e, "body rotation vector: equal at level attitude")
        for a, e in zip("xyz", ("roll", "pitch", "yaw"))
    },
    **{
        f"v_{a}": (f"v{a}", "world frame here, body frame there: equal at identity attitude")
        for a in "xyz"
    },
    **{
        f"v{a}": (f"v{a}", "world frame here, body frame there: equal at identity attitude")
        for a in "xyz"
    },
    **{f"omega_{a}": (e, "exact") for a, e in zip("xyz", ("vroll", "vpitch", "vyaw"))},
    **{f"a_{a}": (f"a{a}", "world frame here, body frame there") for a in "xyz"},
}


def _tangent_names(ekf) -> list[str]:
    names = getattr(ekf.motion, "tangent_names", None)
    if names is None or len(names) != ekf.tangent_dim:
        raise ValueError(
            f"format robot_localization: {type(ekf.motion).__name__} has no tangent_names "
            "to map onto robot_localization's state"
        )
    return list(names)


def process_noise_covariance(ekf, dt: float) -> tuple[list[list[float]], dict]:
    """Q_rl (15 × 15, robot_localization's state order) and the mapping notes.

    Returns:
        ``(matrix, notes)``: notes has ``mapped`` (ours → theirs with its exactness),
        ``dropped`` (our coordinates without a counterpart) and ``undetermined`` (their
        states our model does not determine, at the default).
    """
    q = ekf.process_noise.matrix().detach().cpu().double()
    names = _tangent_names(ekf)
    index: dict[int, int] = {}
    mapped, dropped = {}, []
    for a, name in enumerate(names):
        if name in _NAME_MAP:
            theirs, note = _NAME_MAP[name]
            index[a] = STATE_ORDER.index(theirs)
            mapped[name] = {"to": theirs, "exactness": note}
        else:
            dropped.append(name)
    if len(set(index.values())) != len(index):
        raise ValueError(f"format robot_localization: tangent names {names} map twice")
    matrix = [[0.0] * 15 for _ in range(15)]
    for i, value in enumerate(DEFAULT_DIAGONAL):
        matrix[i][i] = value
    for a, i in index.items():
        for b, j in index.items():
            matrix[i][j] = float(q[a, b]) / dt
    determined = set(index.values())
    undetermined = [STATE_ORDER[i] for i in range(15) if i not in determined]
    notes = {"mapped": mapped, "dropped": dropped, "undetermined": undetermined}
    return matrix, notes


def sensor_covariances(ekf) -> dict[str, dict]:
    """Per sensor: the message covariance fields its learned R fills (row-major lists),
    or why it is no robot_localization input."""
    from torchekf.models import IMU, LinearObservation, PositionSensor

    names = getattr(ekf.motion, "tangent_names", None) or ()
    out: dict[str, dict] = {}
    for name, model in ekf.sensors.items():
        r = ekf.measurement_noise[name].matrix().detach().cpu().double()
        if isinstance(model, IMU):
            out[name] = {
                "message": "sensor_msgs/Imu",
                "angular_velocity_covariance": r[:3, :3].flatten().tolist(),
                "linear_acceleration_covariance": r[3:, 3:].flatten().tolist(),
                "orientation_covariance": "not measured by this sensor model",
            }
            continue
        axes = None
        if isinstance(model, PositionSensor):
            axes = ["x", "y", "z"]
        elif isinstance(model, LinearObservation):
            axes = _picked_positions(model.matrix, names)
        if axes is None:
            out[name] = {
                "message": None,
                "reason": f"{type(model).__name__} is no robot_localization input (it fuses "
                "odometry, pose, twist and IMU messages, not landmark observations)",
            }
            continue
        pose = [[0.0] * 6 for _ in range(6)]
        for i, ai in enumerate(axes):
            for j, aj in enumerate(axes):
                pose[STATE_ORDER.index(ai)][STATE_ORDER.index(aj)] = float(r[i, j])
        out[name] = {
            "message": "geometry_msgs/PoseWithCovarianceStamped (or nav_msgs/Odometry pose)",
            "pose_covariance": [v for row in pose for v in row],
            "determined": axes,
            "undetermined": [a for a in STATE_ORDER[:6] if a not in axes],
        }
    return out


def _picked_positions(matrix, names) -> list[str] | None:
    """The position axes a linear sensor's rows pick (each row a unit vector), or None."""
    axes = []
    for row in matrix.detach().cpu().tolist():
        hot = [i for i, v in enumerate(row) if v != 0]
        if len(hot) != 1 or row[hot[0]] != 1 or hot[0] >= len(names):
            return None
        theirs = _NAME_MAP.get(names[hot[0]], (None,))[0]
        if theirs not in ("x", "y", "z"):
            return None
        axes.append(theirs)
    return axes


def robot_localization_files(ekf, out_dir: Path, dt: float, node: str = "ekf_filter_node"):
    """The two files (path → text, not yet written); see the module docstring."""
    matrix, notes = process_noise_covariance(ekf, dt)
    planar = pose_layout(ekf.motion).kind == "planar"
    flat = ", ".join(repr(v) for row in matrix for v in row)
    header = (
        f"# robot_localization parameters exported by torchekf (learned Q / dt, dt = {dt!r} s).\n"
        f"# Entries of {', '.join(notes['undetermined'])} are robot_localization's defaults,\n"
        "# not learned: see robot_localization_notes.yaml.\n"
    )
    params = (
        f"{header}{node}:\n  ros__parameters:\n"
        f"    frequency: {1.0 / dt!r}\n"
        f"    two_d_mode: {'true' if planar else 'false'}\n"
        "    dynamic_process_noise_covariance: false\n"
        f"    process_noise_covariance: [{flat}]\n"
    )
    notes_doc = {
        "dt": dt,
        "frequency": 1.0 / dt,
        "conversion": "process_noise_covariance = Q / dt (robot_localization adds "
        "delta * process_noise_covariance per prediction of length delta)",
        "state_order": list(STATE_ORDER),
        **notes,
        "undetermined_value": "robot_localization's default diagonal, zero correlations",
        "sensors": sensor_covariances(ekf),
    }
    return {
        out_dir / "robot_localization.yaml": params,
        out_dir / "robot_localization_notes.yaml": yaml.safe_dump(notes_doc, sort_keys=False),
    }
