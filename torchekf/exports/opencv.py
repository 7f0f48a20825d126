"""OpenCV ``FileStorage`` YAML (``cv2.FileStorage(path, cv2.FILE_STORAGE_READ)``).

Nodes: ``image_width``, ``image_height`` (ints), ``camera_matrix`` (3×3) and
``dist_coeffs`` (1×5: k₁ k₂ p₁ p₂ k₃) as ``!!opencv-matrix`` of doubles. A stereo pair
adds what ``cv2.stereoRectify`` would give for a rectified pair: ``R`` = I, ``T`` =
(−b, 0, 0) (the left camera's origin in right-camera coordinates, p_R = R p_L + T),
``R1`` = ``R2`` = I, ``P1`` = [K | 0], ``P2`` = [K | (−f_x b, 0, 0)], and ``baseline`` b
in meters.
"""

from __future__ import annotations

from pathlib import Path

from torchekf.exports.cameras import CameraGeometry, camera_geometries

__all__ = ["opencv_text", "opencv_files"]


def _mat(name: str, rows: list[list[float]]) -> str:
    data = ", ".join(repr(float(v)) for row in rows for v in row)
    return (
        f"{name}: !!opencv-matrix\n   rows: {len(rows)}\n   cols: {len(rows[0])}\n"
        f"   dt: d\n   data: [ {data} ]\n"
    )


def opencv_text(camera: CameraGeometry) -> str:
    """The FileStorage YAML text of one camera or stereo pair."""
    text = (
        "%YAML:1.0\n---\n"
        f"image_width: {camera.width}\n"
        f"image_height: {camera.height}\n"
        + _mat("camera_matrix", camera.camera_matrix())
        + _mat("dist_coeffs", [list(camera.distortion)])
    )
    if camera.baseline is not None:
        eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        text += (
            _mat("R", eye)
            + _mat("T", [[-camera.baseline], [0.0], [0.0]])
            + _mat("R1", eye)
            + _mat("R2", eye)
            + _mat("P1", camera.projection_matrix())
            + _mat("P2", camera.projection_matrix(right=True))
            + f"baseline: {camera.baseline!r}\n"
        )
    return text


def opencv_files(ekf, out_dir: Path) -> dict[Path, str]:
    """``<camera>_opencv.yaml`` of every camera: file path → text (not yet written)."""
    cameras = camera_geometries(ekf)
    if not cameras:
        raise ValueError("format opencv: the filter has no camera (a sensor with intrinsics)")
    return {out_dir / f"{cam.name}_opencv.yaml": opencv_text(cam) for cam in cameras}
