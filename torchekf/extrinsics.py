"""Rigid transforms between robot and sensor frames, and loading them from a URDF.

Convention: a sensor extrinsic is the 4×4 matrix M with p_sensor = M · p_robot (it maps
robot-frame points into the sensor frame). A URDF stores the other direction — the pose
of the sensor link in the base link, p_robot = T · p_sensor with T = [R, t; 0, 1] — so
M = T⁻¹ = [Rᵀ, −Rᵀt; 0, 1].
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from torchekf.lie import se3

__all__ = ["check_transform", "extrinsic_from_urdf", "EXAMPLE_URDF"]

EXAMPLE_URDF = Path(__file__).parent / "data" / "diffdrive_camera.urdf"


def check_transform(value, name: str) -> Tensor:
    """Validate a 4×4 rigid transform (orthonormal rotation with det +1, last row 0 0 0 1).

    Args:
        value: array-like ``(4, 4)``.
        name: argument name for error messages.

    Returns:
        The transform as a float tensor ``(4, 4)``.
    """
    t = torch.as_tensor(value)
    if not torch.is_floating_point(t):
        t = t.to(torch.get_default_dtype())
    if tuple(t.shape) != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {tuple(t.shape)}")
    t64 = t.double()
    rot = t64[:3, :3]
    if not torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64), atol=1e-6):
        raise ValueError(f"{name}[:3, :3] must be a rotation matrix (RᵀR = I)")
    if torch.linalg.det(rot) < 0:
        raise ValueError(f"{name}[:3, :3] must have determinant +1, got a reflection")
    if not torch.allclose(t64[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {t64[3].tolist()}")
    return t


def _origin_matrix(xyz, rpy, dtype: torch.dtype) -> Tensor:
    """[R t; 0 1] of a URDF origin: R = R_z(yaw) R_y(pitch) R_x(roll) (fixed axes x-y-z)."""
    roll, pitch, yaw = (torch.tensor(float(a), dtype=dtype) for a in (rpy or (0.0, 0.0, 0.0)))

    def axis_rotation(angle: Tensor, i: int, j: int) -> Tensor:
        rot = torch.eye(3, dtype=dtype)
        c, s = torch.cos(angle), torch.sin(angle)
        rot[i, i], rot[i, j], rot[j, i], rot[j, j] = c, -s, s, c
        return rot

    out = torch.eye(4, dtype=dtype)
    out[:3, :3] = axis_rotation(yaw, 0, 1) @ axis_rotation(pitch, 2, 0) @ axis_rotation(roll, 1, 2)
    out[:3, 3] = torch.tensor([float(v) for v in (xyz or (0.0, 0.0, 0.0))], dtype=dtype)
    return out


def extrinsic_from_urdf(
    urdf: str | Path, base_link: str, sensor_link: str, dtype: torch.dtype = torch.float64
) -> Tensor:
    """The robot→sensor extrinsic M (p_sensor = M · p_robot) from a URDF.

    The URDF is parsed with pytorch-kinematics' parser; the joint origins on the path
    from ``base_link`` to ``sensor_link`` are composed here in ``dtype`` (at zero joint
    positions), giving the pose T of the sensor in the base, and M = T⁻¹.
    (pytorch-kinematics' own forward kinematics builds URDF rotations in float32, which
    would limit M to ~1e-7.)

    Args:
        urdf: path to the URDF file.
        base_link: the robot's body frame (e.g. ``base_link``).
        sensor_link: the sensor frame (e.g. a REP-103 ``camera_optical_link``).
        dtype: dtype of the result.

    Returns:
        M ``(4, 4)``.
    """
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    path = Path(urdf)
    if not path.is_file():
        raise FileNotFoundError(f"urdf file not found: {path}")
    robot = URDF.from_xml_string(path.read_text())
    links = [link.name for link in robot.links]
    for arg, link in (("base_link", base_link), ("sensor_link", sensor_link)):
        if link not in links:
            raise ValueError(f"{arg} {link!r} is not a link of {path.name}; links: {links}")
    parent_joint = {joint.child: joint for joint in robot.joints}
    pose = torch.eye(4, dtype=dtype)
    link = sensor_link
    while link != base_link:
        if link not in parent_joint:
            raise ValueError(f"sensor_link {sensor_link!r} is not below base_link {base_link!r}")
        joint = parent_joint[link]
        origin = joint.origin
        xyz = origin.xyz if origin is not None else None
        rpy = origin.rpy if origin is not None else None
        pose = _origin_matrix(xyz, rpy, dtype) @ pose
        link = joint.parent
    return se3.inverse(pose)
