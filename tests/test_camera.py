"""Pinhole camera with depth: projection by hand, Jacobians vs autodiff and finite
differences, the mapping function, visibility, URDF extrinsics, learnable intrinsics."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import camera_extrinsic, camera_filter

from torchekf.extrinsics import EXAMPLE_URDF, extrinsic_from_urdf
from torchekf.lie import se3
from torchekf.models import ObservationModel, PinholeDepthCamera, PinholeIntrinsics
from torchekf.models.camera import project_pinhole_depth


def test_extrinsic_from_urdf_by_hand_and_against_pytorch_kinematics():
    import pytorch_kinematics as pk

    m = camera_extrinsic()
    # The camera sits 0.2 m ahead and 0.3 m above base_link: that point maps to the origin.
    torch.testing.assert_close(
        m @ torch.tensor([0.2, 0.0, 0.3, 1.0]), torch.tensor([0.0, 0.0, 0.0, 1.0])
    )
    # Optical frame (z forward, x right, y down), pitched 5° down (optical axis
    # (cos 5°, 0, −sin 5°) in the robot): the robot's forward axis maps to
    # (0, −sin 5°, cos 5°) (above the image centre), its left axis to −x, its up axis
    # to (0, −cos 5°, −sin 5°).
    p = math.radians(5.0)
    rot = m[:3, :3]
    torch.testing.assert_close(rot[:, 0], torch.tensor([0.0, -math.sin(p), math.cos(p)]))
    torch.testing.assert_close(rot[:, 1], torch.tensor([-1.0, 0.0, 0.0]))
    torch.testing.assert_close(rot[:, 2], torch.tensor([0.0, -math.cos(p), -math.sin(p)]))
    chain = pk.build_chain_from_urdf(EXAMPLE_URDF.read_text())
    pose = chain.forward_kinematics(torch.zeros(0, dtype=torch.float32))["camera_optical_link"]
    reference = se3.inverse(pose.get_matrix()[0].double())
    torch.testing.assert_close(m, reference, rtol=0, atol=1e-6)  # pk builds in float32
    with pytest.raises(ValueError, match="sensor_link 'lidar' is not a link"):
        extrinsic_from_urdf(EXAMPLE_URDF, "base_link", "lidar")


def test_projection_by_hand():
    intr = torch.tensor([500.0, 400.0, 320.0, 240.0, 2.0])
    z, _ = project_pinhole_depth(torch.tensor([[0.0, 0.0, 4.0], [1.0, -0.5, 2.0]]), intr, 1e-6)
    torch.testing.assert_close(z[0], torch.tensor([320.0, 240.0, 4.0]))
    u = (500.0 * 1.0 + 2.0 * -0.5) / 2.0 + 320.0
    v = 400.0 * -0.5 / 2.0 + 240.0
    torch.testing.assert_close(z[1], torch.tensor([u, v, 2.0]))


def test_landmark_straight_ahead_projects_to_principal_column():
    cam = PinholeDepthCamera(
        torch.tensor([[5.2, 0.0, 0.3]]), PinholeIntrinsics(500, 500, 320, 240), camera_extrinsic()
    )
    z = cam(torch.zeros(3))
    torch.testing.assert_close(z[0, 0], torch.tensor(320.0))
    # 5 m ahead at camera height, seen by a camera pitched 5° down: above the centre.
    assert z[0, 1] < 240.0
    torch.testing.assert_close(z[0, 1], torch.tensor(240.0 - 500 * math.tan(math.radians(5.0))))
    # Rotate the robot by +90° and put the landmark to its left: same image.
    cam2 = PinholeDepthCamera(
        torch.tensor([[0.0, 5.2, 0.3]]), PinholeIntrinsics(500, 500, 320, 240), camera_extrinsic()
    )
    torch.testing.assert_close(cam2(torch.tensor([0.0, 0.0, math.pi / 2])), z)


def test_jacobian_equals_autodiff_and_finite_differences():
    cam = camera_filter(skew=3.0).sensors["camera"]
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 3, generator=gen)
    z, jac = cam.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(cam, x)
    keep = cam.valid(x)
    assert keep.sum() > 10
    torch.testing.assert_close(z, z_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac[keep], jac_auto[keep], rtol=1e-12, atol=1e-10)
    eps = 1e-6
    for i in range(3):
        e = torch.zeros(3)
        e[i] = eps
        fd = (cam(x + e) - cam(x - e)) / (2 * eps)
        torch.testing.assert_close(jac[..., i][keep], fd[keep], rtol=1e-7, atol=1e-7)


def test_index_selects_blocks():
    cam = camera_filter().sensors["camera"]
    x = torch.randn(3, 3, generator=torch.Generator().manual_seed(1))
    index = torch.tensor([[0, 5], [3, 3], [11, 2]])
    z_all, h_all = cam.jacobian(x)
    z, h = cam.jacobian(x, index)
    for b in range(3):
        torch.testing.assert_close(z[b], z_all[b, index[b]])
        torch.testing.assert_close(h[b], h_all[b, index[b]])
    assert torch.equal(cam.valid(x, index), torch.gather(cam.valid(x), 1, index))


def test_mapping_function_inverts_the_observation():
    cam = camera_filter(skew=1.0).sensors["camera"]
    x = torch.tensor([[0.3, -0.4, 2.0], [1.0, 1.0, -0.5]])
    z = cam(x)
    keep = cam.valid(x)
    torch.testing.assert_close(
        cam.inverse(x, z)[keep], cam.landmarks.expand(2, -1, -1)[keep], rtol=0, atol=1e-10
    )


def test_visibility_and_finite_values_behind_the_camera():
    lms = torch.tensor(
        [[5.0, 0.0, 0.3], [-5.0, 0.0, 0.3], [5.0, 50.0, 0.3], [40.0, 0.0, 0.3], [0.2, 0.0, 0.3]]
    )
    cam = PinholeDepthCamera(
        lms, PinholeIntrinsics(500, 500, 320, 240), camera_extrinsic(), depth_range=(0.2, 20.0)
    )
    x = torch.zeros(1, 3, requires_grad=True)
    vis = cam.visible(x)
    assert vis.tolist() == [
        [True, False, False, False, False]
    ]  # ahead / behind / out of image / too far / at camera
    assert cam.valid(x).tolist() == [[True, False, True, True, False]]
    z, jac = cam.jacobian(x)
    assert torch.isfinite(z).all() and torch.isfinite(jac).all()
    (z.sum() + jac.sum()).backward()
    assert torch.isfinite(x.grad).all()


def test_intrinsics_parameterisation_and_gradcheck():
    intr = PinholeIntrinsics(500.0, 480.0, 320.0, 240.0, 1.0)
    torch.testing.assert_close(intr.values(), torch.tensor([500.0, 480.0, 320.0, 240.0, 1.0]))
    with torch.no_grad():
        intr.focal_scale.copy_(torch.tensor([0.1, -0.1]))
        intr.center_offset.copy_(torch.tensor([0.2, -0.2]))
    torch.testing.assert_close(intr.values(), torch.tensor([550.0, 432.0, 340.0, 220.0, 1.0]))
    torch.testing.assert_close(
        intr.matrix(), torch.tensor([[550.0, 1.0, 340.0], [0.0, 432.0, 220.0], [0.0, 0.0, 1.0]])
    )
    pts = torch.tensor([[0.3, -0.2, 3.0], [1.0, 0.5, 6.0]])
    assert torch.autograd.gradcheck(
        lambda k: project_pinhole_depth(pts, k, 1e-6)[0], (intr.values().detach().requires_grad_(),)
    )
    with pytest.raises(ValueError, match="fx must be > 0"):
        PinholeIntrinsics(0.0, 1.0, 0.0, 0.0)


def test_bad_camera_arguments():
    intr = PinholeIntrinsics(500, 500, 320, 240)
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 3\)"):
        PinholeDepthCamera(torch.zeros(4, 2), intr, torch.eye(4))
    with pytest.raises(ValueError, match="extrinsic must be a 4x4 matrix"):
        PinholeDepthCamera(torch.zeros(4, 3), intr, torch.eye(3))
    with pytest.raises(ValueError, match="must be a rotation matrix"):
        PinholeDepthCamera(torch.zeros(4, 3), intr, 2 * torch.eye(4))
    with pytest.raises(ValueError, match="depth_range"):
        PinholeDepthCamera(torch.zeros(4, 3), intr, torch.eye(4), depth_range=(1.0, 0.5))


def test_a_scalar_skew_offset_of_an_older_file_loads():
    """The skew offset is a 1-vector (a compiled step reads no 0-d tensor); a state dict
    written when it was a scalar still loads, to the same skew s = s₀ + 100 px · offset."""
    args = (520.0, 510.0, 318.0, 242.0, 2.0)
    written = PinholeIntrinsics(*args, learn_skew=True).state_dict()
    written["skew_offset"] = torch.tensor(0.25, dtype=written["skew_offset"].dtype)
    loaded = PinholeIntrinsics(*args, learn_skew=True)
    loaded.load_state_dict(written)
    assert loaded.skew_offset.shape == (1,)
    assert loaded.values()[4].item() == pytest.approx(2.0 + 100.0 * 0.25, rel=1e-15)
    with pytest.raises(RuntimeError, match="size mismatch for skew_offset"):
        loaded.load_state_dict({**written, "skew_offset": torch.zeros(2)})
