"""IMU observation model: level and rotated at rest (+g up), extrinsic rotation, the
lever-arm centripetal and angular-acceleration terms by hand, analytic Jacobian vs the
generic autodiff path and central differences, gradcheck w.r.t. the lever arm."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import central_difference, model_from_spec, model_outputs

from torchekf.lie import so3
from torchekf.lie_spaces import ProductSpace, SO3Space
from torchekf.manifolds import VectorSpace
from torchekf.models.base import ObservationModel
from torchekf.models.imu import IMU, imu_state_space

G = 9.81
V3 = VectorSpace(3)


def full_space() -> ProductSpace:
    return ProductSpace(
        [
            ("R", SO3Space()),
            ("p", V3),
            ("v", V3),
            ("omega", V3),
            ("a", V3),
            ("alpha", V3),
            ("b_g", V3),
            ("b_a", V3),
        ]
    )


def make_state(space, **parts) -> torch.Tensor:
    out = {}
    for name, sub in space.components:
        if name in parts:
            out[name] = torch.as_tensor(parts[name], dtype=torch.get_default_dtype())
        elif isinstance(sub, SO3Space):
            out[name] = torch.eye(3).reshape(9)
        else:
            out[name] = torch.zeros(sub.dim)
    return space.join(out)


def random_state(space, batch, gen) -> torch.Tensor:
    parts = {}
    for name, sub in space.components:
        if isinstance(sub, SO3Space):
            parts[name] = so3.exp(1.3 * torch.randn(*batch, 3, generator=gen)).reshape(*batch, 9)
        else:
            parts[name] = torch.randn(*batch, sub.dim, generator=gen)
    return space.join(parts)


def test_level_at_rest_reads_plus_g():
    imu = IMU()
    assert imu.state_space == imu_state_space()
    z = imu(make_state(imu.state_space))
    assert z.shape == (1, 6)
    torch.testing.assert_close(z[0], torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, G]))


def test_rotated_at_rest():
    """Rolled +90° about x the body y axis points up: accel = (0, g, 0); with biases."""
    imu = IMU()
    R = so3.exp(torch.tensor([math.pi / 2, 0.0, 0.0]))
    bg, ba = [0.01, -0.02, 0.03], [0.1, 0.2, -0.3]
    z = imu(make_state(imu.state_space, R=R.reshape(9), b_g=bg, b_a=ba))[0]
    torch.testing.assert_close(z[:3], torch.tensor(bg))
    torch.testing.assert_close(z[3:], torch.tensor([0.0, G, 0.0]) + torch.tensor(ba))
    # general R: accel = Rᵀ g e₃ (gravity direction in the body frame, pointing up)
    R2 = so3.exp(torch.tensor([0.3, -0.7, 1.1]))
    z2 = imu(make_state(imu.state_space, R=R2.reshape(9)))[0]
    torch.testing.assert_close(z2[3:], G * R2[2])


def test_world_acceleration_and_free_fall():
    """a = −g e₃ (free fall) reads zero specific force; a world-frame a is rotated in."""
    imu = IMU(full_space())
    R = so3.exp(torch.tensor([0.2, 0.5, -0.4]))
    z = imu(make_state(imu.state_space, R=R.reshape(9), a=[0.0, 0.0, -G]))[0]
    torch.testing.assert_close(z[3:], torch.zeros(3), atol=1e-12, rtol=0)
    a = torch.tensor([1.0, -2.0, 0.5])
    z = imu(make_state(imu.state_space, R=R.reshape(9), a=a))[0]
    torch.testing.assert_close(z[3:], R.mT @ (a + torch.tensor([0.0, 0.0, G])))


def test_lever_arm_centripetal_by_hand():
    """ω = (0, 0, w), r = (r, 0, 0): accel_x = −w² r (the level gravity stays on z)."""
    w, r = 2.0, 0.3
    imu = IMU(lever_arm=[r, 0.0, 0.0])
    z = imu(make_state(imu.state_space, omega=[0.0, 0.0, w]))[0]
    torch.testing.assert_close(z, torch.tensor([0.0, 0.0, w, -w * w * r, 0.0, G]))


def test_angular_acceleration_term():
    """α = (0, 0, 1), r = (r, 0, 0): α × r = (0, r, 0) (tangential acceleration)."""
    imu = IMU(full_space(), lever_arm=[0.5, 0.0, 0.0])
    z = imu(make_state(imu.state_space, alpha=[0.0, 0.0, 1.0]))[0]
    torch.testing.assert_close(z[3:], torch.tensor([0.0, 0.5, G]))


def test_imu_rotation_extrinsic():
    """_B R_I = Rz(90°): the IMU x axis is the body y axis, so z = _B R_Iᵀ (…)."""
    Rbi = so3.exp(torch.tensor([0.0, 0.0, math.pi / 2]))
    imu = IMU(imu_rotation=Rbi)
    z = imu(make_state(imu.state_space, omega=[0.0, 1.0, 0.0]))[0]
    torch.testing.assert_close(z, torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, G]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("space", ["default", "full"])
def test_jacobian_matches_autodiff_and_fd(space):
    gen = torch.Generator().manual_seed(0)
    state_space = imu_state_space() if space == "default" else full_space()
    Rbi = so3.exp(torch.tensor([0.4, -0.2, 0.9]))
    imu = IMU(state_space, imu_rotation=Rbi, lever_arm=[0.1, -0.2, 0.05])
    x = random_state(state_space, (4,), gen)
    z, H = imu.jacobian(x)
    z_ad, H_ad = ObservationModel.jacobian(imu, x)
    assert H.shape == (4, 1, 6, state_space.tangent_dim)
    torch.testing.assert_close(z, z_ad, atol=1e-12, rtol=0)
    torch.testing.assert_close(H, H_ad, atol=1e-11, rtol=0)
    zero = torch.zeros(4, state_space.tangent_dim)
    H_fd = central_difference(lambda d: imu(state_space.retract(x, d))[..., 0, :], zero)
    torch.testing.assert_close(H[:, 0], H_fd, atol=1e-7, rtol=0)
    idx = torch.zeros(4, 1, dtype=torch.long)
    z_i, H_i = imu.jacobian(x, idx)
    torch.testing.assert_close(H_i, H)


@pytest.mark.parametrize("batch", [(), (3, 2)])
def test_batched_equals_loop(batch):
    gen = torch.Generator().manual_seed(1)
    imu = IMU(full_space(), lever_arm=[0.1, 0.2, 0.3])
    x = random_state(imu.state_space, batch, gen)
    z, H = imu.jacobian(x)
    xf = x.reshape(-1, x.shape[-1])
    for i in range(xf.shape[0]):
        zi, Hi = imu.jacobian(xf[i])
        torch.testing.assert_close(z.reshape(-1, 1, 6)[i], zi, atol=1e-14, rtol=0)
        torch.testing.assert_close(H.reshape(-1, *H.shape[-3:])[i], Hi, atol=1e-14, rtol=0)


def test_gradcheck_lever_arm():
    gen = torch.Generator().manual_seed(2)
    imu = IMU(full_space(), lever_arm=[0.1, 0.2, 0.3], learn_lever_arm=True)
    assert [n for n, _ in imu.named_parameters()] == ["mount.translation"]
    x = random_state(imu.state_space, (3,), gen)

    def fn(arm):
        return torch.func.functional_call(imu, {"mount.translation": arm}, (x,))

    arm = imu.lever_arm.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (arm,))
    # and through H: autograd vs central differences of a weighted sum
    W = torch.randn(3, 1, 6, imu.state_space.tangent_dim, generator=gen)
    (grad,) = torch.autograd.grad((W * imu.jacobian(x)[1]).sum(), imu.lever_arm)
    fd = torch.zeros(3)
    with torch.no_grad():
        base = imu.lever_arm.clone()
        for i in range(3):
            vals = []
            for sgn in (1.0, -1.0):
                imu.lever_arm.copy_(base)
                imu.lever_arm[i] += sgn * 1e-6
                vals.append((W * imu.jacobian(x)[1]).sum())
            fd[i] = (vals[0] - vals[1]) / 2e-6
        imu.lever_arm.copy_(base)
    torch.testing.assert_close(grad, fd, atol=1e-7, rtol=1e-6)


def test_validation_and_spec():
    with pytest.raises(ValueError):
        IMU(ProductSpace([("R", SO3Space()), ("omega", V3)]))
    with pytest.raises(ValueError):
        IMU(accel="acc")
    with pytest.raises(ValueError):
        IMU(imu_rotation=2 * torch.eye(3))
    # Nothing at its default: a field lost from spec() changes the rebuilt model.
    imu = IMU(
        full_space(),
        imu_rotation=so3.exp(torch.tensor([0.3, -0.2, 0.5])),
        lever_arm=[0.1, -0.05, 0.2],
        learn_lever_arm=True,
        gravity=9.7,
    )
    with pytest.raises(ValueError):
        imu(torch.zeros(5))
    spec = imu.spec()
    assert spec["class"] == "IMU" and spec["accel"] == "a" and spec["angular_accel"] == "alpha"
    again = model_from_spec(spec)
    x = random_state(full_space(), (3,), torch.Generator().manual_seed(8))
    torch.testing.assert_close(model_outputs(again, x), model_outputs(imu, x), rtol=0, atol=1e-15)
