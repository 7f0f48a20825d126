"""Range / bearing / range-bearing sensors: hand-computed values, wrapped residuals,
analytic Jacobians vs autodiff and central finite differences, batching, the ``index``
path, gradcheck, NaN-free behaviour with the landmark on the sensor, spec, errors."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import functional_call, jacfwd, vmap

from torchekf.filter import update
from torchekf.models.base import ObservationModel, gather_blocks
from torchekf.models.range_bearing import BearingSensor, RangeBearingSensor, RangeSensor

CLASSES = (RangeSensor, BearingSensor, RangeBearingSensor)


def central_difference(model, x, eps=1e-6):
    """∂ local(h(x), h(x + δ))/∂δ by central differences, ``(*B, K, m, 3)``."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = eps
        cols.append(model.measurement_space.local(model(x - e), model(x + e)) / (2 * eps))
    return torch.stack(cols, -1)


def landmarks(num=6, seed=0, dim=3):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(num, dim, generator=gen) * 4.0


def states(num=5, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(num, 3, generator=gen) * 0.5
    x[:, 2] = torch.rand(num, generator=gen) * 2 * math.pi - math.pi
    return x


def test_range_by_hand():
    sensor = RangeSensor([[3.0, 4.0], [0.0, -2.0]])
    torch.testing.assert_close(sensor(torch.zeros(3)), torch.tensor([[5.0], [2.0]]))
    # Offset (1, 0) on a robot at the origin facing +y puts the sensor at (0, 1).
    offset = RangeSensor([[3.0, 4.0, 9.0]], sensor_offset=(1.0, 0.0))
    out = offset(torch.tensor([0.0, 0.0, math.pi / 2]))
    torch.testing.assert_close(out, torch.tensor([[math.sqrt(18.0)]]))


def test_bearing_by_hand():
    """Robot at the origin facing +y (θ = π/2): ahead 0, left π/2, right −π/2, behind π."""
    sensor = BearingSensor([[0.0, 3.0], [-1.0, 0.0], [2.0, 0.0], [0.0, -2.0]])
    out = sensor(torch.tensor([0.0, 0.0, math.pi / 2]))[:, 0]
    torch.testing.assert_close(out, torch.tensor([0.0, math.pi / 2, -math.pi / 2, math.pi]))
    # Wrapped: direction 3 rad seen with θ = −3 is 6 − 2π.
    lm = [[math.cos(3.0), math.sin(3.0)]]
    out = BearingSensor(lm)(torch.tensor([0.0, 0.0, -3.0]))
    torch.testing.assert_close(out, torch.tensor([[6.0 - 2 * math.pi]]))


def test_range_bearing_by_hand_with_offset():
    """Robot at (1, 1) facing +x, sensor 0.5 m ahead at (1.5, 1); landmark at (1.5, 3)."""
    sensor = RangeBearingSensor([[1.5, 3.0]], sensor_offset=(0.5, 0.0))
    out = sensor(torch.tensor([1.0, 1.0, 0.0]))
    torch.testing.assert_close(out, torch.tensor([[2.0, math.pi / 2]]))


def test_measurement_spaces_wrap_bearing_only():
    deg = math.pi / 180
    bearing = BearingSensor([[1.0, 0.0]]).measurement_space
    res = bearing.local(torch.tensor([0.0]), torch.tensor([359 * deg]))
    torch.testing.assert_close(res, torch.tensor([-1 * deg]))
    both = RangeBearingSensor([[1.0, 0.0]]).measurement_space
    res = both.local(torch.tensor([1.0, 0.0]), torch.tensor([8.0, 359 * deg]))
    torch.testing.assert_close(res, torch.tensor([7.0, -1 * deg]))
    assert RangeSensor([[1.0, 0.0]]).measurement_space.angle_indices == ()


def test_names_and_dimensions():
    expected = {
        RangeSensor: ("range",),
        BearingSensor: ("bearing",),
        RangeBearingSensor: ("range", "bearing"),
    }
    for cls, names in expected.items():
        m = cls(landmarks(4))
        assert m.measurement_names == names
        assert m.measurement_dim == len(names) and m.num_landmarks == 4
        assert m(states()).shape == (5, 4, len(names))


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.3, -0.2)])
@pytest.mark.parametrize("cls", CLASSES)
def test_analytic_jacobian_equals_autodiff_and_finite_differences(cls, offset):
    model = cls(landmarks(), sensor_offset=offset)
    x = states()
    z, jac = model.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(model, x)
    torch.testing.assert_close(z, z_auto, rtol=0, atol=0)
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, central_difference(model, x), rtol=0, atol=1e-7)
    # And plain vmap(jacfwd) of the forward (away from the bearing's wrap).
    plain = vmap(jacfwd(model))(x)
    torch.testing.assert_close(jac, plain, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batched_equals_loop(shape):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(*shape, 3, generator=gen)
    for cls in CLASSES:
        model = cls(landmarks(5), sensor_offset=(0.1, 0.2))
        z, jac = model.jacobian(x)
        m = model.measurement_dim
        assert z.shape == (*shape, 5, m) and jac.shape == (*shape, 5, m, 3)
        assert model.valid(x).shape == (*shape, 5)
        flat = x.reshape(-1, 3)
        for i in range(flat.shape[0]):
            zi, ji = model.jacobian(flat[i])
            torch.testing.assert_close(z.reshape(-1, 5, m)[i], zi, rtol=0, atol=1e-14)
            torch.testing.assert_close(jac.reshape(-1, 5, m, 3)[i], ji, rtol=0, atol=1e-14)


@pytest.mark.parametrize("cls", CLASSES)
def test_index_path_equals_gathering(cls):
    model = cls(landmarks(7), sensor_offset=(0.2, 0.1))
    x = states(4)
    x[0, :2] = model.landmarks[3, :2] - torch.tensor([0.2, 0.1])  # landmark 3 on the sensor
    x[0, 2] = 0.0
    index = torch.tensor([[3, 0, 6], [1, 1, 2], [6, 5, 4], [0, 2, 3]])
    z, jac = model.jacobian(x)
    z_i, jac_i = model.jacobian(x, index)
    torch.testing.assert_close(z_i, gather_blocks(z, index), rtol=0, atol=0)
    torch.testing.assert_close(jac_i, gather_blocks(jac, index), rtol=0, atol=0)
    valid_i = model.valid(x, index)
    assert torch.equal(valid_i, torch.gather(model.valid(x), 1, index))
    assert not valid_i[0, 0] and valid_i[1:].all()


def test_compact_update_equals_full_update():
    """The filter's index path: measuring a subset gives the same update either way."""
    model = RangeBearingSensor(landmarks(6), sensor_offset=(0.1, 0.0))
    x = states(3)
    cov = torch.diag_embed(torch.tensor([0.3, 0.2, 0.1])).expand(3, 3, 3).clone()
    z = model(x + torch.tensor([0.1, -0.1, 0.05]))
    mask = torch.tensor([[1, 0, 1, 0, 0, 1], [0, 0, 0, 1, 0, 0], [1, 1, 1, 1, 0, 1]]).bool()
    chol = torch.diag(torch.tensor([0.1, 0.02]))
    full = update(x, cov, model, chol, z, mask, compact=False)
    small = update(x, cov, model, chol, z, mask, compact=True)
    torch.testing.assert_close(small.mean, full.mean)
    torch.testing.assert_close(small.cov, full.cov)
    torch.testing.assert_close(small.log_likelihood, full.log_likelihood)
    torch.testing.assert_close(small.innovation, full.innovation)


@pytest.mark.parametrize("cls", CLASSES)
def test_gradcheck_wrt_state(cls):
    model = cls(landmarks(4), sensor_offset=(0.2, -0.1))
    x = states(3).requires_grad_(True)
    assert torch.autograd.gradcheck(model, (x,))
    # The analytic Jacobian is differentiable too (it is in the filter's graph).
    assert torch.autograd.gradcheck(lambda s: model.jacobian(s)[1], (x,))


def test_learnable_sensor_offset_gradcheck():
    model = RangeBearingSensor(landmarks(4), sensor_offset=(0.2, -0.1), learn_sensor_offset=True)
    # The offset (o_x, o_y) is the mount's translation (o_x, o_y, 0).
    assert isinstance(model.mount.translation, torch.nn.Parameter)
    x = states(3)

    offset = torch.tensor([0.2, -0.1, 0.0], requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda o: functional_call(model, {"mount.translation": o}, (x,)), (offset,)
    )
    model.jacobian(x)[1].sum().backward()
    grad = model.mount.translation.grad
    assert grad is not None and grad[:2].abs().sum() > 0 and grad[2] == 0


@pytest.mark.parametrize("cls", CLASSES)
def test_landmark_on_the_sensor_is_invalid_and_nan_free(cls):
    model = cls([[1.0, 2.0], [4.0, -1.0]], sensor_offset=(0.5, 0.0), learn_sensor_offset=True)
    # Robot at (0.5, 2) facing +x: the sensor sits exactly on landmark 0.
    x = torch.tensor([[0.5, 2.0, 0.0], [0.5 + 1e-8, 2.0, 0.0]], requires_grad=True)
    z, jac = model.jacobian(x)
    assert torch.isfinite(z).all() and torch.isfinite(jac).all()
    assert torch.equal(model.valid(x), torch.tensor([[False, True], [False, True]]))
    assert torch.equal(model.visible(x), model.valid(x))
    assert (z[:, 0] == 0).all() and (jac[:, 0] == 0).all()
    (z.sum() + jac.sum() + model(x).sum()).backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(model.mount.translation.grad).all()
    # The generic autodiff path agrees there (and is NaN-free as well).
    z_auto, jac_auto = ObservationModel.jacobian(model, x.detach())
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(z, z_auto, rtol=0, atol=0)


def test_visible_respects_range_limits():
    model = RangeBearingSensor([[1.0, 0.0], [3.0, 0.0], [10.0, 0.0]], max_range=5.0, min_range=2.0)
    assert torch.equal(model.visible(torch.zeros(3)), torch.tensor([False, True, False]))
    assert model.valid(torch.zeros(3)).all()
    unlimited = RangeBearingSensor([[1.0, 0.0], [1e6, 0.0]])
    assert unlimited.visible(torch.zeros(2, 3)).all()


@pytest.mark.parametrize("cls", CLASSES)
def test_spec_rebuilds_the_model(cls):
    model = cls(landmarks(3), sensor_offset=(0.1, 0.2), max_range=8.0, min_range=0.5)
    spec = model.spec()
    assert spec["class"] == cls.__name__ and isinstance(spec["landmarks"], list)
    rebuilt = cls(**{k: v for k, v in spec.items() if k != "class"})
    assert rebuilt.spec() == spec
    x = states()
    torch.testing.assert_close(rebuilt(x), model(x), rtol=0, atol=0)


def test_landmark_height_is_ignored():
    flat = RangeBearingSensor(landmarks(4, dim=3)[:, :2])
    tall = RangeBearingSensor(landmarks(4, dim=3))
    torch.testing.assert_close(flat(states()), tall(states()), rtol=0, atol=0)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 2\) or \(K, 3\)"):
        RangeSensor(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="landmarks must have shape"):
        BearingSensor([1.0, 2.0])
    with pytest.raises(ValueError, match="landmarks must have shape"):
        RangeBearingSensor(torch.zeros(0, 2))
    with pytest.raises(ValueError, match="landmarks must be finite"):
        RangeBearingSensor([[math.nan, 0.0]])
    with pytest.raises(ValueError, match="sensor_offset must be two finite numbers"):
        RangeBearingSensor([[1.0, 0.0]], sensor_offset=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="min_range must be a finite number >= 0"):
        RangeSensor([[1.0, 0.0]], min_range=-1.0)
    with pytest.raises(ValueError, match="max_range must be > min_range"):
        RangeSensor([[1.0, 0.0]], max_range=1.0, min_range=2.0)
