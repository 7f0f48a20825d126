"""Position sensors on an SE(3) pose: hand values, the derived H = [−I, q^] and
[R, −R ℓ^], analytic Jacobians vs the generic autodiff path and central differences
through SE3Space.retract, product states, batching, index, gradcheck of the lever arm,
the inverse, spec round trips, a filter run and argument errors."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import PR_SPACE, central_difference, pose_to_pr_layout, pr_other_columns
from torch import nn
from torch.func import functional_call

from torchekf.filter import ExtendedKalmanFilter
from torchekf.lie import se3, so3
from torchekf.lie_spaces import ProductSpace, SE3Space, SO3Space
from torchekf.manifolds import VectorSpace
from torchekf.models.base import ObservationModel
from torchekf.models.pose_sensors import LandmarkPositionSensor, PositionSensor
from torchekf.models.rigid_body import PoseKinematics
from torchekf.noise import DiagonalCovariance
from torchekf.sim import simulate

PRODUCT = ProductSpace([("pose", SE3Space()), ("bias", VectorSpace(3))])


def pose(rotvec, position) -> torch.Tensor:
    rot = so3.exp(torch.as_tensor(rotvec, dtype=torch.get_default_dtype()))
    return SE3Space.from_rotation_translation(rot, torch.as_tensor(position))


def random_states(batch, space, seed=0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    xi = torch.randn(*batch, 6, generator=gen)
    xi[..., 3:] *= 1.2
    x = SE3Space.from_matrix(se3.exp(xi))
    if space == PR_SPACE:
        return pose_to_pr_layout(x, seed)
    if space.dim > 12:
        x = torch.cat((x, torch.randn(*batch, space.dim - 12, generator=gen)), -1)
    return x


def offset_extrinsic() -> torch.Tensor:
    """A sensor rotated by (0.3, −0.2, 0.5) rad and shifted by (0.1, −0.2, 0.3) m."""
    return se3.from_rotation_translation(
        so3.exp(torch.tensor([0.3, -0.2, 0.5])), torch.tensor([0.1, -0.2, 0.3])
    )


LANDMARKS = torch.tensor(
    [[4.0, 1.0, 0.5], [-2.0, 3.0, 1.0], [0.5, -4.0, 2.0], [3.0, 3.0, -1.0], [-1.0, -1.0, 0.2]],
    dtype=torch.float64,
)


def make(kind: str, space=None):
    if kind == "gps":
        return PositionSensor([0.4, -0.3, 0.8], state_space=space)
    if kind == "gps0":
        return PositionSensor(state_space=space)
    if kind == "landmarks":
        return LandmarkPositionSensor(LANDMARKS, state_space=space)
    return LandmarkPositionSensor(LANDMARKS, offset_extrinsic(), state_space=space)


KINDS = ["gps", "gps0", "landmarks", "landmarks_extrinsic"]
SPACES = [None, PRODUCT]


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


def test_position_sensor_by_hand():
    gps = PositionSensor([0.5, 0.0, 0.0])
    torch.testing.assert_close(gps(pose([0, 0, 0], [1.0, 2.0, 3.0])), torch.tensor([[1.5, 2, 3]]))
    # Yawed by +90°: the antenna ahead of the body is at +y in the world.
    torch.testing.assert_close(
        gps(pose([0, 0, math.pi / 2], [1.0, 2.0, 3.0])), torch.tensor([[1.0, 2.5, 3.0]])
    )
    assert gps.measurement_names == ("x", "y", "z") and gps.num_landmarks == 1
    # H = [R, −R ℓ^]: a yaw error ω_z moves the antenna by ω_z ẑ × Rℓ.
    x = pose([0, 0, math.pi / 2], [1.0, 2.0, 3.0])
    _, jac = gps.jacobian(x)
    rot = SE3Space.rotation(x)
    torch.testing.assert_close(jac[0, :, :3], rot)
    torch.testing.assert_close(jac[0, :, 5], torch.tensor([-0.5, 0.0, 0.0]))


def test_landmark_position_sensor_by_hand_and_derived_jacobian():
    sensor = LandmarkPositionSensor([[1.0, 2.0, 0.0], [1.0, 0.0, 3.0]])
    x = pose([0, 0, math.pi / 2], [1.0, 0.0, 0.0])
    # The first landmark is 2 m along world y, i.e. straight ahead of the yawed body.
    z = sensor(x)
    torch.testing.assert_close(z, torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 3.0]]))
    # Derived: ∂q/∂v = −I, ∂q/∂ω = q^ (right perturbation).
    _, jac = sensor.jacobian(x)
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(jac[..., :3], -eye)
    torch.testing.assert_close(jac[..., 3:], so3.hat(z))


@pytest.mark.parametrize("space", SPACES + [PR_SPACE], ids=["se3", "product", "p_R"])
@pytest.mark.parametrize("kind", KINDS)
def test_jacobian_equals_autodiff_and_finite_differences(kind, space):
    model = make(kind, space)
    x = random_states((4,), model.state_space)
    z, jac = model.jacobian(x)
    z_auto, jac_auto = ObservationModel.jacobian(model, x)
    assert jac.shape == (4, model.num_landmarks, 3, model.state_space.tangent_dim)
    torch.testing.assert_close(z, z_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, jac_auto, rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, retract_fd(model, x), rtol=1e-7, atol=1e-7)
    if space == PRODUCT:
        assert (jac[..., 6:] == 0).all()  # other components of the state
    if space == PR_SPACE:
        assert (jac[..., pr_other_columns()] == 0).all()


def test_position_rotation_layout_reads_the_same_pose():
    """The p/R layout measures the same values as the SE(3) layout of the same pose, and
    a world-frame shift δp of the GPS moves z by exactly δp (∂z/∂δp = I)."""
    x = random_states((3,), SE3Space(), seed=7)
    x_pr = pose_to_pr_layout(x, seed=7)
    for kind in KINDS:
        torch.testing.assert_close(make(kind, PR_SPACE)(x_pr), make(kind)(x), rtol=0, atol=1e-14)
    _, jac = make("gps", PR_SPACE).jacobian(x_pr)
    torch.testing.assert_close(
        jac[..., PR_SPACE.tangent_slice("p")], torch.eye(3).expand(3, 1, 3, 3), rtol=0, atol=1e-14
    )


@pytest.mark.parametrize("kind", KINDS)
def test_batched_equals_loop(kind):
    model = make(kind)
    x = random_states((3, 2), model.state_space, seed=1)
    z, jac = model.jacobian(x)
    assert z.shape == (3, 2, model.num_landmarks, 3)
    torch.testing.assert_close(model(x), z)
    for i in range(3):
        for j in range(2):
            z1, jac1 = model.jacobian(x[i, j])
            torch.testing.assert_close(model(x[i, j]), z[i, j], rtol=0, atol=1e-14)
            torch.testing.assert_close(z1, z[i, j], rtol=0, atol=1e-14)
            torch.testing.assert_close(jac1, jac[i, j], rtol=0, atol=1e-14)


def test_index_equals_gathering():
    x = random_states((3,), SE3Space(), seed=2)
    sensor = make("landmarks_extrinsic")
    index = torch.tensor([[0, 4], [3, 3], [2, 1]])
    z_all, h_all = sensor.jacobian(x)
    z, h = sensor.jacobian(x, index)
    for b in range(3):
        torch.testing.assert_close(z[b], z_all[b, index[b]], rtol=0, atol=1e-14)
        torch.testing.assert_close(h[b], h_all[b, index[b]], rtol=0, atol=1e-14)
    assert torch.equal(sensor.valid(x, index), torch.gather(sensor.valid(x), 1, index))
    gps = make("gps")
    z_all, h_all = gps.jacobian(x)
    z, h = gps.jacobian(x, torch.zeros(3, 1, dtype=torch.long))
    torch.testing.assert_close(z, z_all, rtol=0, atol=0)
    torch.testing.assert_close(h, h_all, rtol=0, atol=0)


def test_lever_arm_gradcheck_and_learnable_flag():
    gps = PositionSensor([0.4, -0.3, 0.8], learn_lever_arm=True)
    assert [n for n, _ in gps.named_parameters()] == ["mount.translation"]
    assert list(PositionSensor().parameters()) == []
    x = random_states((3,), SE3Space(), seed=3)
    arm = gps.lever_arm.detach().clone().requires_grad_()
    for method in ("forward", "jacobian"):
        wrapped = Call(gps, method)
        assert torch.autograd.gradcheck(
            lambda a, w=wrapped: functional_call(w, {"model.mount.translation": a}, (x,)), (arm,)
        )
    # The gradient of the measurement w.r.t. the lever arm is R.
    jac = torch.autograd.functional.jacobian(
        lambda a: functional_call(gps, {"mount.translation": a}, (x,)), arm
    )
    torch.testing.assert_close(jac[:, 0], SE3Space.rotation(x))


def test_inverse_round_trip():
    sensor = make("landmarks_extrinsic", PRODUCT)
    x = random_states((2, 3), PRODUCT, seed=4)
    back = sensor.inverse(x, sensor(x))
    torch.testing.assert_close(back, LANDMARKS.expand(2, 3, -1, -1), rtol=0, atol=1e-10)


def test_visible_range_and_valid_default():
    sensor = LandmarkPositionSensor(LANDMARKS, max_range=4.2)
    x = pose([0, 0, 0], [0.0, 0.0, 0.0])
    dist = LANDMARKS.norm(dim=-1)
    assert sensor.visible(x).tolist() == (dist < 4.2).tolist()
    assert sensor.valid(x).all() and LandmarkPositionSensor(LANDMARKS).visible(x).all()


@pytest.mark.parametrize("kind", KINDS)
def test_spec_round_trip(kind):
    model = make(kind, PRODUCT)
    spec = model.spec()
    assert spec["class"] == type(model).__name__
    again = type(model)(**{k: v for k, v in spec.items() if k != "class"})
    assert again.state_space == PRODUCT
    x = random_states((2,), PRODUCT, seed=5)
    torch.testing.assert_close(again.jacobian(x), model.jacobian(x), rtol=0, atol=1e-14)


def test_filter_with_gps_and_landmarks_learns_the_lever_arm_gradient():
    gps = PositionSensor([0.3, 0.0, 0.5], learn_lever_arm=True)
    marks = LandmarkPositionSensor(LANDMARKS * 3.0, max_range=30.0)
    q = DiagonalCovariance([0.02, 0.02, 0.02, 0.01, 0.01, 0.01])
    ekf = ExtendedKalmanFilter(
        PoseKinematics(),
        q,
        {"gps": gps, "marks": marks},
        {"gps": DiagonalCovariance([0.5, 0.5, 0.5]), "marks": DiagonalCovariance([0.1] * 3)},
    )
    gen = torch.Generator().manual_seed(0)
    controls = torch.zeros(2, 8, 6)
    controls[..., 0] = 1.0
    controls[..., 5] = 0.3
    x0 = random_states((2,), SE3Space(), seed=6)
    data = simulate(ekf, controls, x0, torch.full((6,), 0.1), 0.1, generator=gen)
    out = ekf(
        data["controls"],
        {"gps": data["meas_gps"], "marks": data["meas_marks"]},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        {"gps": data["mask_gps"], "marks": data["mask_marks"]},
    )
    assert torch.isfinite(out.log_likelihood).all()
    (-out.log_likelihood.sum()).backward()
    assert torch.isfinite(gps.lever_arm.grad).all() and gps.lever_arm.grad.abs().sum() > 0
    error = SE3Space().local(out.mean[:, -1], data["states"][:, -1])
    assert error.norm(dim=-1).max() < 0.5


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"lever_arm must have shape \(3,\)"):
        PositionSensor([0.0, 1.0])
    with pytest.raises(ValueError, match="lever_arm must be finite"):
        PositionSensor([0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="state_space must be SE3Space"):
        PositionSensor(state_space=SO3Space())
    with pytest.raises(ValueError, match="state_space must be SE3Space"):
        PositionSensor(state_space=ProductSpace([("b", VectorSpace(3)), ("T", SE3Space())]))
    with pytest.raises(ValueError, match=r"landmarks must have shape \(K, 3\)"):
        LandmarkPositionSensor(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="landmarks must be finite"):
        LandmarkPositionSensor([[0.0, math.inf, 0.0]])
    with pytest.raises(ValueError, match="extrinsic must be a 4x4 matrix"):
        LandmarkPositionSensor(LANDMARKS, torch.eye(3))
    with pytest.raises(ValueError, match="max_range must be > min_range"):
        LandmarkPositionSensor(LANDMARKS, max_range=-1.0)
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 15\)"):
        make("gps", PRODUCT)(torch.zeros(2, 12))
    with pytest.raises(ValueError, match=r"state must have shape \(\*B, 12\)"):
        make("landmarks").jacobian(torch.zeros(2, 9))
