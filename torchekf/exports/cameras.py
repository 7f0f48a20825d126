"""The camera calibration a filter holds, in the terms of the deployed formats.

Every sensor with ``intrinsics`` (f_x, f_y, c_x, c_y, s) and an ``image_size`` is a
camera. Its distortion vector is the OpenCV / ROS ``plumb_bob`` (k₁, k₂, p₁, p₂, k₃):
the radial model x_d = x_n (1 + a₁ r² + a₂ r⁴) is exactly k₁ = a₁, k₂ = a₂,
p₁ = p₂ = k₃ = 0, and a camera without ``distortion`` has all five zero. A sensor with a
``baseline`` b is a rectified stereo pair: both images share K, the right camera sits at
+b along the left camera's x axis.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CameraGeometry", "camera_geometries"]


@dataclass(frozen=True)
class CameraGeometry:
    """One camera (or stereo pair) of a filter.

    Attributes:
        name: the sensor name.
        width, height: image size in pixels.
        fx, fy, cx, cy, skew: intrinsics in pixels.
        distortion: (k₁, k₂, p₁, p₂, k₃).
        baseline: b in meters for a stereo pair, else None.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float
    distortion: tuple[float, float, float, float, float]
    baseline: float | None

    def camera_matrix(self) -> list[list[float]]:
        """K = [[f_x, s, c_x], [0, f_y, c_y], [0, 0, 1]]."""
        return [[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    def projection_matrix(self, right: bool = False) -> list[list[float]]:
        """P = [K | t] with t = (−f_x b, 0, 0) for the right camera of a pair, else 0."""
        tx = -self.fx * self.baseline if right else 0.0
        k = self.camera_matrix()
        return [k[0] + [tx], k[1] + [0.0], k[2] + [0.0]]


def _pixels(value: float, what: str, name: str) -> int:
    if float(value) != int(value):
        raise ValueError(f"sensor {name!r}: image {what} {value} is not a whole number of pixels")
    return int(value)


def camera_geometries(ekf) -> list[CameraGeometry]:
    """The cameras of ``ekf`` (sensors with ``intrinsics`` and ``image_size``), in order."""
    out = []
    for name, model in ekf.sensors.items():
        intrinsics = getattr(model, "intrinsics", None)
        size = getattr(model, "image_size", None)
        if intrinsics is None or size is None:
            continue
        fx, fy, cx, cy, skew = (float(v) for v in intrinsics.values().detach().cpu())
        distortion = getattr(model, "distortion", None)
        k1, k2 = (0.0, 0.0) if distortion is None else (float(v) for v in distortion.detach())
        baseline = getattr(model, "baseline", None)
        out.append(
            CameraGeometry(
                name=name,
                width=_pixels(size[0], "width", name),
                height=_pixels(size[1], "height", name),
                fx=fx,
                fy=fy,
                cx=cx,
                cy=cy,
                skew=skew,
                distortion=(k1, k2, 0.0, 0.0, 0.0),
                baseline=None if baseline is None else float(baseline.detach()),
            )
        )
    return out
