"""Radial distortion (undistorted → distorted), its Newton inverse, the monotone range,
the distorted pinhole camera on an SE(3) pose (hand values, Jacobians vs autodiff and
central differences, batching, index, gradcheck of a₁, a₂ and the intrinsics, inverse
with depth, fold-back points, finite values behind the camera, spec) and the spherical
projection (convention, agreement with the lidar, inverse, finite gradients)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import PR_SPACE, central_difference, pose_to_pr_layout, pr_other_columns
from torch import nn
from torch.func import functional_call, jacfwd, vmap

from torchekf.lie import se3, so3
from torchekf.lie_spaces import ProductSpace, SE3Space
from torchekf.manifolds import VectorSpace
from torchekf.models import RangeAzimuthElevationLidar
from torchekf.models.base import ObservationModel
from torchekf.models.distortion import (
    RadialPinholeCamera,
    distort,
    distort_jacobian,
    distortion_is_monotone,
    spherical_direction,
    spherical_projection,
    undistort,
)

PRODUCT = ProductSpace([("pose", SE3Space()), ("bias", VectorSpace(2))])
OPTICAL = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
INTRINSICS = {"fx": 500.0, "fy": 480.0, "cx": 320.0, "cy": 240.0, "skew": 1.5}
MODERATE = [(-0.3, 0.1), (0.2, -0.05), (-0.15, 0.0), (0.1, 0.02)]


def extrinsic() -> torch.Tensor:
    centre = torch.tensor([0.2, 0.0, 0.3])
    return se3.from_rotation_translation(OPTICAL, -OPTICAL @ centre)


def pose(rotvec, position) -> torch.Tensor:
    rot = so3.exp(torch.as_tensor(rotvec, dtype=torch.get_default_dtype()))
    return SE3Space.from_rotation_translation(rot, torch.as_tensor(position))


def landmarks(num=8, seed=0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(num, 3, generator=gen)
    return torch.stack((4.0 + 6.0 * u[:, 0], 4.0 * u[:, 1] - 2.0, 4.0 * u[:, 2] - 1.7), -1)


def camera(space=None, num=8, **kw) -> RadialPinholeCamera:
    kw.setdefault("learn_skew", True)
    return RadialPinholeCamera(
        landmarks(num), dict(INTRINSICS), (-0.25, 0.08), extrinsic(), state_space=space, **kw
    )


def random_states(batch, space, seed=0, scale=0.15) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = SE3Space.from_matrix(se3.exp(scale * torch.randn(*batch, 6, generator=gen)))
    if space == PR_SPACE:
        return pose_to_pr_layout(x, seed)
    if space.dim > 12:
        x = torch.cat((x, torch.randn(*batch, space.dim - 12, generator=gen)), -1)
    return x


def plane_points(num=50, radius=0.8, seed=0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    angle = 2 * math.pi * torch.rand(num, generator=gen)
    r = radius * torch.rand(num, generator=gen).sqrt()
    return torch.stack((r * torch.cos(angle), r * torch.sin(angle)), -1)


class Call(nn.Module):
    """forward = model.<method>(...), so functional_call can swap the model's parameters."""

    def __init__(self, model, method):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *args):
        return getattr(self.model, self.method)(*args)


# --- radial distortion -------------------------------------------------------------------


def test_distort_by_hand_and_its_jacobian():
    x = torch.tensor([[0.2, 0.1], [0.0, 0.0], [-0.5, 0.4]])
    g = 1 - 0.2 * 0.05 + 0.05 * 0.05**2
    out = distort(x, -0.2, 0.05)
    torch.testing.assert_close(out[0], torch.tensor([0.2 * g, 0.1 * g]))
    torch.testing.assert_close(out[1], torch.zeros(2))
    torch.testing.assert_close(distort(x, 0.0, 0.0), x)  # no distortion
    # Barrel (a₁ < 0) pulls points towards the centre, pincushion pushes them out.
    assert (distort(x[[0, 2]], -0.2, 0.0).norm(dim=-1) < x[[0, 2]].norm(dim=-1)).all()
    assert (distort(x[[0, 2]], 0.2, 0.0).norm(dim=-1) > x[[0, 2]].norm(dim=-1)).all()
    x_d, jac = distort_jacobian(x, -0.2, 0.05)
    torch.testing.assert_close(x_d, out)
    torch.testing.assert_close(jac, vmap(jacfwd(lambda p: distort(p, -0.2, 0.05)))(x))


@pytest.mark.parametrize("a1, a2", MODERATE)
def test_undistort_inverts_distort(a1, a2):
    x_n = plane_points()
    assert distortion_is_monotone(x_n.pow(2).sum(-1), a1, a2).all()
    x_d = distort(x_n, a1, a2)
    torch.testing.assert_close(undistort(x_d, a1, a2), x_n, rtol=0, atol=1e-10)
    torch.testing.assert_close(distort(undistort(x_n, a1, a2), a1, a2), x_n, rtol=0, atol=1e-10)
    # The lecture's polynomial x = x_d (1 + a₁ r_d² + a₂ r_d⁴) is NOT the inverse of distort.
    r2 = x_d.pow(2).sum(-1, keepdim=True)
    lecture = x_d * (1 + a1 * r2 + a2 * r2 * r2)
    assert (lecture - x_n).abs().max() > 1e-3


def test_undistort_gradients_are_the_implicit_ones():
    x_d = distort(plane_points(6, seed=1), -0.3, 0.1).requires_grad_()
    a = torch.tensor([-0.3, 0.1], requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, c: undistort(p, c[0], c[1]), (x_d, a))
    # d undistort / d x_d is the inverse of d distort / d x_n.
    x_n = undistort(x_d.detach(), -0.3, 0.1)
    _, jac = distort_jacobian(x_n, -0.3, 0.1)
    inv = vmap(jacfwd(lambda p: undistort(p, -0.3, 0.1)))(x_d.detach())
    torch.testing.assert_close(inv @ jac, torch.eye(2).expand(6, 2, 2), rtol=0, atol=1e-10)
    assert torch.isfinite(vmap(jacfwd(lambda p: undistort(p, -0.3, 0.1)))(torch.zeros(1, 2))).all()


def test_monotone_range():
    # a₁ = −0.5, a₂ = 0: 1 − 1.5 r² > 0 ⇔ r² < 2/3.
    r2 = torch.tensor([0.0, 0.6, 0.7, 5.0])
    assert distortion_is_monotone(r2, -0.5, 0.0).tolist() == [True, True, False, False]
    # a₁ = −1, a₂ = 0.4: 1 − 3t + 2t² < 0 on (0.5, 1); positive again beyond, but the map
    # has already folded, so every r² ≥ 0.5 is out.
    r2 = torch.tensor([0.4, 0.6, 2.0])
    assert distortion_is_monotone(r2, -1.0, 0.4).tolist() == [True, False, False]
    assert distortion_is_monotone(torch.tensor([1e6]), 0.1, 0.02).all()  # pincushion


def test_bad_distortion_arguments():
    with pytest.raises(ValueError, match=r"x_n must have shape \(\*B, 2\)"):
        distort(torch.zeros(3), 0.1, 0.0)
    with pytest.raises(ValueError, match=r"x_d must have shape \(\*B, 2\)"):
        undistort(torch.zeros(4, 3), 0.1, 0.0)
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        undistort(torch.zeros(4, 2), 0.1, 0.0, iterations=0)


# --- distorted pinhole camera --------------------------------------------------------------


def test_camera_by_hand():
    # On the optical axis: the principal point, whatever the distortion.
    cam = RadialPinholeCamera([[5.2, 0.0, 0.3]], INTRINSICS, (-0.3, 0.1), extrinsic())
    torch.testing.assert_close(cam(pose([0, 0, 0], [0, 0, 0])), torch.tensor([[320.0, 240.0]]))
    # Off axis, identity extrinsic: x_n = (0.4, 0.2), r² = 0.2.
    cam = RadialPinholeCamera([[0.8, 0.4, 2.0]], INTRINSICS, (-0.2, 0.05))
    g = 1 - 0.2 * 0.2 + 0.05 * 0.04
    u = 500 * 0.4 * g + 1.5 * 0.2 * g + 320
    v = 480 * 0.2 * g + 240
    torch.testing.assert_close(cam(pose([0, 0, 0], [0, 0, 0])), torch.tensor([[u, v]]))
    assert cam.measurement_names == ("u", "v")


@pytest.mark.parametrize("space", [None, PRODUCT, PR_SPACE], ids=["se3", "product", "p_R"])
def test_camera_jacobian_equals_autodiff_and_finite_differences(space):
    cam = camera(space)
    x = random_states((4,), cam.state_space, seed=1)
    z, jac = cam.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(cam, x)
    assert cam.valid(x).all()
    torch.testing.assert_close(z, z_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, jac_auto, rtol=1e-12, atol=1e-10)
    zero = torch.zeros(4, cam.state_space.tangent_dim)
    fd = central_difference(lambda d: cam(cam.state_space.retract(x, d)), zero)
    torch.testing.assert_close(jac, fd, rtol=1e-7, atol=1e-7)
    if space == PRODUCT:
        assert (jac[..., 6:] == 0).all()
    if space == PR_SPACE:
        assert (jac[..., pr_other_columns()] == 0).all()


def test_camera_batched_equals_loop_and_index_equals_gathering():
    cam = camera()
    x = random_states((3, 2), SE3Space(), seed=2)
    z, jac = cam.jacobian(x)
    torch.testing.assert_close(cam(x), z)
    for i in range(3):
        for j in range(2):
            z1, jac1 = cam.jacobian(x[i, j])
            torch.testing.assert_close(z1, z[i, j], rtol=0, atol=1e-12)
            torch.testing.assert_close(jac1, jac[i, j], rtol=0, atol=1e-12)
    x = x[:, 1]
    index = torch.tensor([[1, 0], [7, 7], [4, 2]])
    z_all, h_all = cam.jacobian(x)
    z, h = cam.jacobian(x, index)
    for b in range(3):
        torch.testing.assert_close(z[b], z_all[b, index[b]], rtol=0, atol=1e-12)
        torch.testing.assert_close(h[b], h_all[b, index[b]], rtol=0, atol=1e-12)
    assert torch.equal(cam.valid(x, index), torch.gather(cam.valid(x), 1, index))


def test_camera_gradcheck_distortion_and_intrinsics():
    cam = camera(num=3)
    x = random_states((2,), SE3Space(), seed=3)
    params = {f"model.{n}": p.detach().clone().requires_grad_() for n, p in cam.named_parameters()}
    assert set(params) == {
        "model.distortion",
        "model.intrinsics.focal_scale",
        "model.intrinsics.center_offset",
        "model.intrinsics.skew_offset",
    }
    keys = sorted(params)
    for method in ("forward", "jacobian"):
        wrapped = Call(cam, method)

        def fn(*values, w=wrapped):
            return functional_call(w, dict(zip(keys, values)), (x,))

        assert torch.autograd.gradcheck(fn, tuple(params[k] for k in keys))


def test_camera_inverse_with_depth_round_trips():
    cam = camera(PRODUCT)
    x = random_states((2, 3), PRODUCT, seed=4)
    p_c = cam.sensor_points(x, cam.landmarks)[0]
    back = cam.inverse(x, cam(x), p_c[..., 2])
    torch.testing.assert_close(back, cam.landmarks.expand(2, 3, -1, -1), rtol=0, atol=1e-10)


def test_fold_back_points_are_not_valid_and_values_stay_finite():
    # Strong barrel a₁ = −0.4: x_n = 2 maps to x_d = 2 (1 − 1.6) = −1.2, i.e. a point far to
    # the right of the field of view would land on the LEFT half of the image.
    lms = torch.tensor([[2.0, 0.0, 1.0], [0.2, 0.1, 1.0], [0.0, 0.0, -3.0], [0.0, 0.0, 0.0]])
    cam = RadialPinholeCamera(lms, {"fx": 100, "fy": 100, "cx": 320, "cy": 240}, (-0.4, 0.0))
    x = torch.zeros(1, 12)
    x[0, [0, 5, 10]] = 1.0
    x.requires_grad_()
    z = cam(x)
    torch.testing.assert_close(z[0, 0], torch.tensor([320 - 100 * 1.2, 240.0]))  # in the image
    assert cam.valid(x).tolist() == [[False, True, False, False]]
    assert cam.visible(x).tolist() == [[False, True, False, False]]
    z, jac = cam.jacobian(x)
    assert torch.isfinite(z).all() and torch.isfinite(jac).all()
    (z.sum() + jac.sum()).backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(cam.distortion.grad).all()


def test_camera_spec_round_trip_and_bad_arguments():
    cam = camera(PRODUCT, learn_distortion=False)
    spec = cam.spec()
    assert spec["class"] == "RadialPinholeCamera"
    assert spec["distortion"] == pytest.approx([-0.25, 0.08])
    again = RadialPinholeCamera(**{k: v for k, v in spec.items() if k != "class"})
    x = random_states((2,), PRODUCT, seed=5)
    torch.testing.assert_close(again.jacobian(x), cam.jacobian(x), rtol=0, atol=1e-12)
    assert again.spec() == spec and "distortion" not in dict(again.named_parameters())
    with pytest.raises(ValueError, match=r"distortion must be two finite numbers"):
        RadialPinholeCamera(landmarks(), INTRINSICS, (0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"distortion must be two finite numbers"):
        RadialPinholeCamera(landmarks(), INTRINSICS, (math.nan, 0.0))
    with pytest.raises(ValueError, match="depth_range"):
        RadialPinholeCamera(landmarks(), INTRINSICS, depth_range=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 14\)"):
        cam(torch.zeros(12))


# --- spherical projection ------------------------------------------------------------------


def test_spherical_projection_convention():
    pts = torch.tensor(
        [
            [0.0, 0.0, 2.0],  # straight ahead
            [-1.0, 0.0, 0.0],  # to the left (optical x is right)
            [0.0, -3.0, 0.0],  # up (optical y is down)
            [-1.0, -1.0, 1.0],  # ahead-left-up
            [1.0, 0.5, -1.0],  # behind, right, down
        ]
    )
    angles = spherical_projection(pts)
    expected = torch.tensor(
        [
            [0.0, 0.0],
            [math.pi / 2, 0.0],
            [0.0, math.pi / 2],
            [math.pi / 4, math.atan2(1.0, math.sqrt(2.0))],
            [-3 * math.pi / 4, math.atan2(-0.5, math.sqrt(2.0))],
        ]
    )
    torch.testing.assert_close(angles, expected)
    # The same directions in the regular frame (forward, left, up) = (Z, −X, −Y).
    regular = torch.stack((pts[:, 2], -pts[:, 0], -pts[:, 1]), -1)
    torch.testing.assert_close(spherical_projection(regular, frame="regular"), expected)
    # π_s(p) = p / ‖p‖ is recovered from the angles.
    torch.testing.assert_close(spherical_direction(angles), pts / pts.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(
        spherical_direction(angles, frame="regular"),
        regular / regular.norm(dim=-1, keepdim=True),
    )


def test_spherical_projection_matches_the_lidar_azimuth_elevation():
    gen = torch.Generator().manual_seed(0)
    pts = 5.0 * torch.randn(10, 3, generator=gen)
    lidar = RangeAzimuthElevationLidar(pts)
    z = lidar(torch.zeros(3))  # at the origin, identity extrinsic: m̄ = m (regular frame)
    torch.testing.assert_close(spherical_projection(pts, frame="regular"), z[:, 1:])


def test_spherical_projection_gradients_and_poles():
    pts = torch.randn(6, 3, generator=torch.Generator().manual_seed(1)).requires_grad_()
    assert torch.autograd.gradcheck(spherical_projection, (pts,))
    poles = torch.tensor([[0.0, -2.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    angles = spherical_projection(poles)
    torch.testing.assert_close(
        angles.detach(), torch.tensor([[0, math.pi / 2], [0, -math.pi / 2], [0, 0]])
    )
    angles.sum().backward()
    assert torch.isfinite(poles.grad).all()
    with pytest.raises(ValueError, match="frame must be one of"):
        spherical_projection(pts, frame="camera")
    with pytest.raises(ValueError, match=r"points must have shape \(\*B, 3\)"):
        spherical_projection(torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"angles must have shape \(\*B, 2\)"):
        spherical_direction(torch.zeros(3))
