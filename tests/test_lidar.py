"""Range-azimuth(-elevation) lidars: hand-computed values, the elevation formula, the
inverse model, analytic Jacobians vs autodiff and central finite differences, batching,
the ``index`` path, gradcheck, NaN-free degenerate geometry, spec, errors, and a short
Ackermann + 2-D lidar filter run."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import jacfwd, vmap

from torchekf.filter import ExtendedKalmanFilter
from torchekf.models import Ackermann
from torchekf.models.base import ObservationModel, gather_blocks
from torchekf.models.lidar import RangeAzimuthElevationLidar, RangeAzimuthLidar
from torchekf.noise import DiagonalCovariance

CLASSES = (RangeAzimuthElevationLidar, RangeAzimuthLidar)


def central_difference(model, x, eps=1e-6):
    """∂ local(h(x), h(x + δ))/∂δ by central differences, ``(*B, K, m, 3)``."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = eps
        cols.append(model.measurement_space.local(model(x - e), model(x + e)) / (2 * eps))
    return torch.stack(cols, -1)


def extrinsic(yaw=0.4, pitch=0.1, t=(0.2, -0.1, -0.8)):
    """A robot→lidar M = [Rᵀ, −Rᵀt] for a lidar at t, rotated by yaw then pitch."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rot = rz @ ry
    out = torch.eye(4)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ torch.tensor(t)
    return out


def landmarks(num=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(num, 3, generator=gen) * torch.tensor([4.0, 4.0, 1.0])


def states(num=5, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(num, 3, generator=gen) * 0.5
    x[:, 2] = torch.rand(num, generator=gen) * 2 * math.pi - math.pi
    return x


def test_values_by_hand():
    """Identity extrinsic, robot at the origin facing +y (θ = π/2)."""
    lidar = RangeAzimuthElevationLidar([[0.0, 3.0, 4.0], [-2.0, 0.0, 0.0], [0.0, -1.0, -1.0]])
    out = lidar(torch.tensor([0.0, 0.0, math.pi / 2]))
    expected = torch.tensor(
        [
            [5.0, 0.0, math.atan2(4.0, 3.0)],  # ahead and up
            [2.0, math.pi / 2, 0.0],  # to the left
            [math.sqrt(2.0), math.pi, -math.pi / 4],  # behind and down: azimuth ±π
        ]
    )
    residual = lidar.measurement_space.local(expected, out)
    torch.testing.assert_close(residual, torch.zeros(3, 3))
    assert out[2, 1].abs() > 3.14
    planar = RangeAzimuthLidar([[0.0, 3.0, 4.0], [-2.0, 0.0, 0.0]])
    out = planar(torch.tensor([0.0, 0.0, math.pi / 2]))
    torch.testing.assert_close(out, torch.tensor([[3.0, 0.0], [2.0, math.pi / 2]]))
    flat = RangeAzimuthLidar([[0.0, 3.0], [-2.0, 0.0]])  # (K, 2): z = 0
    torch.testing.assert_close(flat(torch.tensor([0.0, 0.0, math.pi / 2])), out)


def test_extrinsic_by_hand():
    """A lidar 1 m above the robot origin, turned to look left: M = [R_z(π/2)ᵀ, −Rᵀt]."""
    m = extrinsic(yaw=math.pi / 2, pitch=0.0, t=(0.0, 0.0, 1.0))
    lidar = RangeAzimuthElevationLidar([[0.0, 2.0, 1.0], [3.0, 0.0, 0.0]], m)
    out = lidar(torch.zeros(3))
    expected = torch.tensor([[2.0, 0.0, 0.0], [math.sqrt(10.0), -math.pi / 2, -math.atan(1 / 3)]])
    torch.testing.assert_close(out, expected)


def test_elevation_is_asin_of_height_over_range():
    lidar = RangeAzimuthElevationLidar(landmarks(8), extrinsic())
    x = states()
    z = lidar(x)
    points = lidar.sensor_points(x, lidar.landmarks)[0]
    torch.testing.assert_close(z[..., 2], torch.asin(points[..., 2] / z[..., 0]))
    torch.testing.assert_close(z[..., 0], torch.linalg.vector_norm(points, dim=-1))
    torch.testing.assert_close(z[..., 1], torch.atan2(points[..., 1], points[..., 0]))
    # The lecture's arctan(m̄_z/‖m̄‖) is a different (wrong) function.
    wrong = torch.atan(points[..., 2] / z[..., 0])
    assert (wrong - z[..., 2]).abs().max() > 1e-2


def test_azimuth_residual_wraps():
    deg = math.pi / 180
    space = RangeAzimuthElevationLidar(landmarks(2)).measurement_space
    res = space.local(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([2.0, 359 * deg, 0.5]))
    torch.testing.assert_close(res, torch.tensor([1.0, -1 * deg, 0.5]))
    assert space.angle_indices == (1,)
    assert RangeAzimuthLidar(landmarks(2)).measurement_space.angle_indices == (1,)


def test_inverse_of_forward_is_the_landmarks():
    lm = landmarks(8)
    lidar = RangeAzimuthElevationLidar(lm, extrinsic())
    x = states()
    back = lidar.inverse(x, lidar(x))
    torch.testing.assert_close(back, lm.expand(5, 8, 3), rtol=0, atol=1e-10)
    # The planar lidar lifts into its scan plane: exact for landmarks in that plane.
    level = extrinsic(yaw=0.7, pitch=0.0, t=(0.3, 0.1, 0.5))
    in_plane = torch.cat((lm[:, :2], torch.full((8, 1), 0.5)), -1)
    planar = RangeAzimuthLidar(in_plane, level)
    torch.testing.assert_close(
        planar.inverse(x, planar(x)), in_plane.expand(5, 8, 3), atol=1e-10, rtol=0
    )
    # For a level scanner, poles off the plane come back at the right (x, y).
    poles = RangeAzimuthLidar(lm, level)
    back = poles.inverse(x, poles(x))
    torch.testing.assert_close(back[..., :2], lm[:, :2].expand(5, 8, 2), atol=1e-10, rtol=0)


@pytest.mark.parametrize("cls", CLASSES)
def test_analytic_jacobian_equals_autodiff_and_finite_differences(cls):
    model = cls(landmarks(), extrinsic())
    x = states()
    z, jac = model.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(model, x)
    torch.testing.assert_close(z, z_auto, rtol=0, atol=0)
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, central_difference(model, x), rtol=0, atol=1e-7)
    torch.testing.assert_close(jac, vmap(jacfwd(model))(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batched_equals_loop(shape):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(*shape, 3, generator=gen)
    for cls in CLASSES:
        model = cls(landmarks(5), extrinsic())
        z, jac = model.jacobian(x)
        m = model.measurement_dim
        assert z.shape == (*shape, 5, m) and jac.shape == (*shape, 5, m, 3)
        assert model.valid(x).shape == (*shape, 5) and model.visible(x).shape == (*shape, 5)
        flat = x.reshape(-1, 3)
        for i in range(flat.shape[0]):
            zi, ji = model.jacobian(flat[i])
            # Equal up to rounding (vectorised atan2 / sqrt kernels differ by size).
            torch.testing.assert_close(z.reshape(-1, 5, m)[i], zi, rtol=0, atol=1e-14)
            torch.testing.assert_close(jac.reshape(-1, 5, m, 3)[i], ji, rtol=0, atol=1e-14)


@pytest.mark.parametrize("cls", CLASSES)
def test_index_path_equals_gathering(cls):
    lm = landmarks(7)
    lm[3] = torch.tensor([0.0, 0.0, 2.0])  # straight above the lidar of sample 0
    model = cls(lm)
    x = states(4)
    x[0] = torch.tensor([0.0, 0.0, 0.3])
    index = torch.tensor([[3, 0, 6], [1, 1, 2], [6, 5, 4], [0, 2, 3]])
    z, jac = model.jacobian(x)
    z_i, jac_i = model.jacobian(x, index)
    torch.testing.assert_close(z_i, gather_blocks(z, index), rtol=0, atol=0)
    torch.testing.assert_close(jac_i, gather_blocks(jac, index), rtol=0, atol=0)
    valid_i = model.valid(x, index)
    assert torch.equal(valid_i, torch.gather(model.valid(x), 1, index))
    assert not valid_i[0, 0] and valid_i[1:].all()


@pytest.mark.parametrize("cls", CLASSES)
def test_gradcheck_wrt_state(cls):
    model = cls(landmarks(4), extrinsic())
    x = states(3).requires_grad_(True)
    assert torch.autograd.gradcheck(model, (x,))
    assert torch.autograd.gradcheck(lambda s: model.jacobian(s)[1], (x,))


@pytest.mark.parametrize("cls", CLASSES)
def test_degenerate_geometry_is_invalid_and_nan_free(cls):
    """A landmark at the lidar (r = 0) and one straight above it (no azimuth)."""
    model = cls([[1.0, 2.0, 0.0], [1.0, 2.0, 3.0], [4.0, 0.0, 1.0]])
    x = torch.tensor([[1.0, 2.0, 0.5], [1.0, 2.0 + 1e-9, -1.0]], requires_grad=True)
    z, jac = model.jacobian(x)
    assert torch.isfinite(z).all() and torch.isfinite(jac).all()
    expected = torch.tensor([[False, False, True], [False, False, True]])
    assert torch.equal(model.valid(x), expected) and torch.equal(model.visible(x), expected)
    assert (z[:, :2] == 0).all() and (jac[:, :2] == 0).all()
    (z.sum() + jac.sum() + model(x).sum()).backward()
    assert torch.isfinite(x.grad).all()
    z_auto, jac_auto = ObservationModel.jacobian(model, x.detach())
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)


def test_visible_respects_range_limits():
    lm = [[1.0, 0.0, 0.0], [3.0, 0.0, 3.0], [10.0, 0.0, 0.0]]
    lidar = RangeAzimuthElevationLidar(lm, max_range=4.0, min_range=2.0)
    # 3-D range of the second landmark is √18 > 4; its range in the scan plane is 3.
    assert torch.equal(lidar.visible(torch.zeros(3)), torch.tensor([False, False, False]))
    planar = RangeAzimuthLidar(lm, max_range=4.0, min_range=2.0)
    assert torch.equal(planar.visible(torch.zeros(3)), torch.tensor([False, True, False]))


@pytest.mark.parametrize("cls", CLASSES)
def test_spec_rebuilds_the_model(cls):
    model = cls(landmarks(3), extrinsic(), max_range=30.0, min_range=0.1)
    spec = model.spec()
    assert spec["class"] == cls.__name__ and isinstance(spec["landmarks"], list)
    assert model.measurement_names == ("range", "azimuth", "elevation")[: model.measurement_dim]
    rebuilt = cls(**{k: v for k, v in spec.items() if k != "class"})
    assert rebuilt.spec() == spec
    x = states()
    torch.testing.assert_close(rebuilt(x), model(x), rtol=0, atol=0)


def test_ackermann_with_planar_lidar_filter_runs():
    """Simulate a car among poles and filter it; the estimate stays close to the truth."""
    from torchekf.sim import simulate

    gen = torch.Generator().manual_seed(0)
    angle = torch.linspace(0, 2 * math.pi, 9)[:-1]
    poles = torch.stack((8 * torch.cos(angle), 8 * torch.sin(angle), torch.ones(8)), -1)
    lidar = RangeAzimuthLidar(poles, extrinsic(yaw=0.0, pitch=0.0, t=(1.0, 0.0, 0.4)), 12.0)
    ekf = ExtendedKalmanFilter(
        Ackermann(2.5),
        DiagonalCovariance([0.02, 0.02, 0.01]),
        {"lidar": lidar},
        {"lidar": DiagonalCovariance([0.05, 0.01])},
    )
    controls = torch.stack((torch.full((2, 40), 2.0), torch.full((2, 40), 0.2)), -1)
    data = simulate(ekf, controls, torch.zeros(2, 3), [0.2, 0.2, 0.05], 0.1, generator=gen)
    out = ekf(
        controls,
        {"lidar": data["meas_lidar"]},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        masks={"lidar": data["mask_lidar"]},
    )
    assert torch.isfinite(out.log_likelihood).all()
    err = ekf.motion.state_space.local(out.mean, data["states"])
    assert err[..., :2].abs().max() < 0.3 and err[..., 2].abs().max() < 0.1
    assert data["mask_lidar"].any(-1).all()  # some pole in range at every step
    assert 0.7 < (out.nis.sum() / out.count.sum()).detach().item() < 1.3  # consistent: NIS ≈ dof


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 3\)"):
        RangeAzimuthElevationLidar(torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 2\) or \(K, 3\)"):
        RangeAzimuthLidar(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="landmarks must be finite"):
        RangeAzimuthLidar([[math.inf, 0.0]])
    with pytest.raises(ValueError, match="extrinsic must be a 4x4 matrix"):
        RangeAzimuthElevationLidar(landmarks(2), torch.eye(3))
    with pytest.raises(ValueError, match="rotation matrix"):
        RangeAzimuthElevationLidar(landmarks(2), 2 * torch.eye(4))
    with pytest.raises(ValueError, match="max_range must be > min_range"):
        RangeAzimuthLidar(landmarks(2), max_range=0.0)
    with pytest.raises(ValueError, match="min_range must be a finite number >= 0"):
        RangeAzimuthElevationLidar(landmarks(2), min_range=math.nan)
