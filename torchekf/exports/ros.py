"""ROS ``camera_info`` YAML in the camera_calibration_parsers layout.

Keys: ``image_width``, ``image_height``, ``camera_name``, ``camera_matrix`` (K, 3×3),
``distortion_model: plumb_bob``, ``distortion_coefficients`` (1×5: k₁ k₂ p₁ p₂ k₃),
``rectification_matrix`` (R = I: the images are rectified, or a mono camera),
``projection_matrix`` (P = [K | t], 3×4); every matrix as ``{rows, cols, data}`` with
``data`` row-major. A stereo pair gives two files, ``<name>_left.yaml`` with t = 0 and
``<name>_right.yaml`` with t = (−f_x b, 0, 0), the ROS convention for the baseline.
"""

from __future__ import annotations

from pathlib import Path

from torchekf.exports.cameras import CameraGeometry, camera_geometries

__all__ = ["camera_info_text", "camera_info_files"]


def _matrix(rows: list[list[float]]) -> str:
    data = ", ".join(repr(float(v)) for row in rows for v in row)
    return f"\n  rows: {len(rows)}\n  cols: {len(rows[0])}\n  data: [{data}]"


def camera_info_text(camera: CameraGeometry, camera_name: str, right: bool = False) -> str:
    """The camera_info YAML text of one camera (the right one of a pair with ``right``)."""
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    return (
        f"image_width: {camera.width}\n"
        f"image_height: {camera.height}\n"
        f"camera_name: {camera_name}\n"
        f"camera_matrix:{_matrix(camera.camera_matrix())}\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:{_matrix([list(camera.distortion)])}\n"
        f"rectification_matrix:{_matrix(eye)}\n"
        f"projection_matrix:{_matrix(camera.projection_matrix(right))}\n"
    )


def camera_info_files(ekf, out_dir: Path) -> dict[Path, str]:
    """camera_info files of every camera of ``ekf``: file path → text (not yet written).

    Raises:
        ValueError: the filter has no camera.
    """
    cameras = camera_geometries(ekf)
    if not cameras:
        raise ValueError("format camera_info: the filter has no camera (a sensor with intrinsics)")
    out: dict[Path, str] = {}
    for cam in cameras:
        if cam.baseline is None:
            out[out_dir / f"{cam.name}.yaml"] = camera_info_text(cam, cam.name)
        else:
            for side in ("left", "right"):
                name = f"{cam.name}_{side}"
                out[out_dir / f"{name}.yaml"] = camera_info_text(cam, name, side == "right")
    return out
