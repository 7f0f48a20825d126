"""Stereo camera on an SE(3) pose: disparity f b / Z and the four-row model by hand,
analytic Jacobians vs the generic autodiff path and central differences through
SE3Space.retract, product states, batching, index, gradcheck of the intrinsics and the
baseline, triangulation round trips, visibility in both images, finite values behind
the camera, spec round trips, a filter run and argument errors."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import PR_SPACE, central_difference, pose_to_pr_layout, pr_other_columns
from torch import nn
from torch.func import functional_call

from torchekf.filter import ExtendedKalmanFilter
from torchekf.lie import se3, so3
from torchekf.lie_spaces import ProductSpace, SE3Space
from torchekf.manifolds import VectorSpace
from torchekf.models import PinholeIntrinsics
from torchekf.models.base import ObservationModel
from torchekf.models.rigid_body import PoseKinematics
from torchekf.models.stereo import StereoCamera
from torchekf.noise import DiagonalCovariance
from torchekf.sim import simulate

PRODUCT = ProductSpace([("pose", SE3Space()), ("velocity", VectorSpace(3))])
# Regular (x forward, y left, z up) → optical (x right, y down, z forward): the lecture's ₒR_r.
OPTICAL = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
INTRINSICS = {"fx": 500.0, "fy": 480.0, "cx": 320.0, "cy": 240.0, "skew": 2.0}


def extrinsic() -> torch.Tensor:
    """Left camera 0.2 m ahead of and 0.3 m above the body, looking forward."""
    centre = torch.tensor([0.2, 0.0, 0.3])
    return se3.from_rotation_translation(OPTICAL, -OPTICAL @ centre)


def pose(rotvec, position) -> torch.Tensor:
    rot = so3.exp(torch.as_tensor(rotvec, dtype=torch.get_default_dtype()))
    return SE3Space.from_rotation_translation(rot, torch.as_tensor(position))


def landmarks(num=8, seed=0) -> torch.Tensor:
    """Ahead of the body (x 4..10 m), within ±2 m laterally and vertically."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(num, 3, generator=gen)
    return torch.stack((4.0 + 6.0 * u[:, 0], 4.0 * u[:, 1] - 2.0, 4.0 * u[:, 2] - 1.7), -1)


def camera(space=None, **kw) -> StereoCamera:
    kw.setdefault("learn_skew", True)
    return StereoCamera(landmarks(), dict(INTRINSICS), 0.12, extrinsic(), state_space=space, **kw)


def random_states(batch, space, seed=0, scale=0.15) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = SE3Space.from_matrix(se3.exp(scale * torch.randn(*batch, 6, generator=gen)))
    if space == PR_SPACE:
        return pose_to_pr_layout(x, seed)
    if space.dim > 12:
        x = torch.cat((x, torch.randn(*batch, space.dim - 12, generator=gen)), -1)
    return x


def retract_fd(model, x, eps=1e-6):
    space = model.state_space
    zero = torch.zeros(*x.shape[:-1], space.tangent_dim)
    return central_difference(lambda d: model(space.retract(x, d)), zero, eps)


class Call(nn.Module):
    """forward = model.<method>(...), so functional_call can swap the model's parameters."""

    def __init__(self, model, method):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *args):
        return getattr(self.model, self.method)(*args)


def test_disparity_and_pixels_by_hand():
    # On the optical axis 5 m ahead: (c_x, c_y, f_x b / Z), for any pose of the body.
    cam = StereoCamera([[5.2, 0.0, 0.3]], INTRINSICS, 0.12, extrinsic())
    torch.testing.assert_close(cam(pose([0, 0, 0], [0, 0, 0])), torch.tensor([[320, 240, 12.0]]))
    cam2 = StereoCamera([[1.0, 7.2, 0.3]], INTRINSICS, 0.12, extrinsic())
    torch.testing.assert_close(
        cam2(pose([0, 0, math.pi / 2], [1.0, 2.0, 0.0])), torch.tensor([[320, 240, 12.0]])
    )
    # Off axis, identity extrinsic (the state is the optical frame), skew 2.
    cam3 = StereoCamera([[1.0, -0.5, 2.0]], INTRINSICS, 0.12)
    x = pose([0, 0, 0], [0, 0, 0])
    u_l = (500 * 1.0 + 2 * -0.5) / 2 + 320
    u_r = (500 * (1.0 - 0.12) + 2 * -0.5) / 2 + 320
    v = 480 * -0.5 / 2 + 240
    torch.testing.assert_close(cam3(x), torch.tensor([[u_l, v, 500 * 0.12 / 2]]))
    # The lecture's four-row model: v_R = v_L and u_L − u_R = f_x b / Z.
    torch.testing.assert_close(cam3.stereo_pixels(x), torch.tensor([[u_l, v, u_r, v]]))
    four = camera().stereo_pixels(random_states((3,), SE3Space()))
    z = camera()(random_states((3,), SE3Space()))
    torch.testing.assert_close(four[..., 1], four[..., 3])
    torch.testing.assert_close(four[..., 0] - four[..., 2], z[..., 2])
    assert cam.measurement_names == ("u", "v", "disparity")
    torch.testing.assert_close(cam.baseline, torch.tensor(0.12))


@pytest.mark.parametrize("space", [None, PRODUCT, PR_SPACE], ids=["se3", "product", "p_R"])
def test_jacobian_equals_autodiff_and_finite_differences(space):
    cam = camera(space)
    x = random_states((4,), cam.state_space, seed=1)
    z, jac = cam.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(cam, x)
    assert cam.valid(x).all()
    assert jac.shape == (4, 8, 3, cam.state_space.tangent_dim)
    torch.testing.assert_close(z, z_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, jac_auto, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(jac, retract_fd(cam, x), rtol=1e-7, atol=1e-7)
    if space == PRODUCT:
        assert (jac[..., 6:] == 0).all()
    if space == PR_SPACE:
        assert (jac[..., pr_other_columns()] == 0).all()


def test_batched_equals_loop_and_index_equals_gathering():
    cam = camera()
    x = random_states((3, 2), SE3Space(), seed=2)
    z, jac = cam.jacobian(x)
    torch.testing.assert_close(cam(x), z)
    for i in range(3):
        for j in range(2):
            z1, jac1 = cam.jacobian(x[i, j])
            torch.testing.assert_close(z1, z[i, j], rtol=0, atol=1e-12)
            torch.testing.assert_close(jac1, jac[i, j], rtol=0, atol=1e-12)
    x = x[:, 0]
    index = torch.tensor([[0, 5, 7], [3, 3, 1], [6, 2, 4]])
    z_all, h_all = cam.jacobian(x)
    z, h = cam.jacobian(x, index)
    for b in range(3):
        torch.testing.assert_close(z[b], z_all[b, index[b]], rtol=0, atol=1e-12)
        torch.testing.assert_close(h[b], h_all[b, index[b]], rtol=0, atol=1e-12)
    x_behind = pose([0, 0, math.pi], [0, 0, 0]).expand(3, 12)
    for state in (x, x_behind):
        assert torch.equal(cam.valid(state, index), torch.gather(cam.valid(state), 1, index))


def test_gradcheck_intrinsics_and_baseline():
    cam = StereoCamera(landmarks(3), dict(INTRINSICS), 0.12, extrinsic(), learn_skew=True)
    names = {n for n, _ in cam.named_parameters()}
    assert names == {
        "log_baseline",
        "intrinsics.focal_scale",
        "intrinsics.center_offset",
        "intrinsics.skew_offset",
    }
    x = random_states((2,), SE3Space(), seed=3)
    params = {f"model.{n}": p.detach().clone().requires_grad_() for n, p in cam.named_parameters()}
    keys = sorted(params)
    for method in ("forward", "jacobian"):
        wrapped = Call(cam, method)

        def fn(*values, w=wrapped):
            return functional_call(w, dict(zip(keys, values)), (x,))

        assert torch.autograd.gradcheck(fn, tuple(params[k] for k in keys))
    # ∂d/∂log b = d.
    lb = cam.log_baseline.detach().clone().requires_grad_()
    d = functional_call(cam, {"log_baseline": lb}, (x,))[..., 2]
    (grad,) = torch.autograd.grad(d.sum(), lb)
    torch.testing.assert_close(grad, d.sum().detach())


def test_triangulation_inverts_the_observation():
    cam = camera(PRODUCT)
    with torch.no_grad():
        cam.intrinsics.center_offset.copy_(torch.tensor([0.1, -0.05]))
        cam.log_baseline.add_(0.3)
    x = random_states((2, 3), PRODUCT, seed=4)
    back = cam.inverse(x, cam(x))
    torch.testing.assert_close(back, cam.landmarks.expand(2, 3, -1, -1), rtol=0, atol=1e-10)
    bad = cam.inverse(x, torch.zeros(2, 3, 8, 3))  # d = 0: finite placeholder
    assert torch.isfinite(bad).all()


def test_visibility_in_both_images_and_finite_values_behind_the_camera():
    # Optical frame = state (identity extrinsic), pose at the origin, f_x b = 60 px·m.
    lms = torch.tensor(
        [
            [0.0, 0.0, 5.0],  # centre
            [0.0, 0.0, -5.0],  # behind
            [-3.15, 0.0, 5.0],  # u_L = 5 inside, u_R = −7 outside the right image
            [3.5, 0.0, 5.0],  # u_L = 670 outside the left image, u_R = 658 too
            [0.0, 0.0, 40.0],  # too far
            [0.0, 0.0, 0.0],  # at the camera centre
            [0.3, -2.6, 5.0],  # v < 0
        ]
    )
    cam = StereoCamera(lms, {"fx": 500, "fy": 500, "cx": 320, "cy": 240}, 0.12)
    x = torch.zeros(1, 12)
    x[0, [0, 5, 10]] = 1.0
    x.requires_grad_()
    assert cam.visible(x).tolist() == [[True, False, False, False, False, False, False]]
    assert cam.valid(x).tolist() == [[True, False, True, True, True, False, True]]
    z, jac = cam.jacobian(x)
    assert torch.isfinite(z).all() and torch.isfinite(jac).all()
    (z.sum() + jac.sum()).backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in cam.parameters())
    z_auto, jac_auto = ObservationModel.jacobian(cam, x.detach())
    assert torch.isfinite(jac_auto).all()


def test_spec_round_trip():
    cam = camera(PRODUCT, learn_baseline=False)
    with torch.no_grad():
        cam.intrinsics.focal_scale.add_(0.01)
    spec = cam.spec()
    assert spec["class"] == "StereoCamera" and spec["learn_baseline"] is False
    assert spec["baseline"] == pytest.approx(0.12)
    again = StereoCamera(**{k: v for k, v in spec.items() if k != "class"})
    x = random_states((2,), PRODUCT, seed=5)
    torch.testing.assert_close(again.jacobian(x), cam.jacobian(x), rtol=0, atol=1e-12)
    assert again.spec() == spec
    assert "log_baseline" not in dict(again.named_parameters())


def test_filter_run_reaches_the_baseline_and_intrinsics():
    cam = StereoCamera(
        landmarks(20, seed=7) * torch.tensor([1.5, 2.0, 1.0]),
        dict(INTRINSICS),
        0.12,
        extrinsic(),
        depth_range=(0.3, 30.0),
    )
    ekf = ExtendedKalmanFilter(
        PoseKinematics(),
        DiagonalCovariance([0.02, 0.02, 0.02, 0.01, 0.01, 0.01]),
        {"stereo": cam},
        {"stereo": DiagonalCovariance([1.0, 1.0, 0.3])},
    )
    gen = torch.Generator().manual_seed(0)
    controls = torch.zeros(2, 8, 6)
    controls[..., 0] = 0.5
    controls[..., 5] = 0.1
    x0 = pose([0, 0, 0], [0, 0, 0]).expand(2, 12)
    data = simulate(ekf, controls, x0, torch.full((6,), 0.05), 0.1, generator=gen)
    assert data["mask_stereo"].float().mean() > 0.5
    out = ekf(
        data["controls"],
        {"stereo": data["meas_stereo"]},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        {"stereo": data["mask_stereo"]},
    )
    assert torch.isfinite(out.log_likelihood).all()
    (-out.log_likelihood.sum()).backward()
    for p in (cam.log_baseline, cam.intrinsics.focal_scale, cam.intrinsics.center_offset):
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_bad_arguments():
    lms = landmarks()
    with pytest.raises(ValueError, match="baseline must be a finite number > 0"):
        StereoCamera(lms, INTRINSICS, 0.0)
    with pytest.raises(ValueError, match="baseline must be a finite number > 0"):
        StereoCamera(lms, INTRINSICS, math.inf)
    with pytest.raises(ValueError, match="baseline must be a finite number > 0"):
        StereoCamera(lms, INTRINSICS, "wide")
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 3\)"):
        StereoCamera(torch.zeros(0, 3), INTRINSICS, 0.1)
    with pytest.raises(ValueError, match="must be a rotation matrix"):
        StereoCamera(lms, INTRINSICS, 0.1, 2 * torch.eye(4))
    with pytest.raises(ValueError, match="depth_range"):
        StereoCamera(lms, INTRINSICS, 0.1, depth_range=(1.0, 0.5))
    with pytest.raises(ValueError, match="image_size"):
        StereoCamera(lms, INTRINSICS, 0.1, image_size=(640, 0))
    with pytest.raises(ValueError, match=r"missing \['fy'\], unknown \['k1'\]"):
        StereoCamera(lms, {"fx": 1.0, "cx": 0.0, "cy": 0.0, "k1": 0.1}, 0.1)
    with pytest.raises(ValueError, match="intrinsics must be a PinholeIntrinsics or a mapping"):
        StereoCamera(lms, [500, 500, 320, 240], 0.1)
    with pytest.raises(ValueError, match="learn_intrinsics=False contradicts"):
        StereoCamera(lms, PinholeIntrinsics(500, 500, 320, 240), 0.1, learn_intrinsics=False)
    with pytest.raises(ValueError, match="fx must be > 0"):
        StereoCamera(lms, {"fx": -1, "fy": 1, "cx": 0, "cy": 0}, 0.1)
    with pytest.raises(ValueError, match="state_space must be SE3Space"):
        StereoCamera(lms, INTRINSICS, 0.1, state_space=VectorSpace(12))
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 12\)"):
        StereoCamera(lms, INTRINSICS, 0.1)(torch.zeros(3))
