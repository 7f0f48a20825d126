"""3-D rigid-body motion models: hand values, quaternion ↔ matrix agreement, the planar
differential drive embedded in SE(3), odometry composition, analytic Jacobians vs the
generic autodiff path and central differences, batching, gradcheck, ω → 0 and |ω|τ → π."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import central_difference, model_from_spec, model_outputs
from torch.func import jacfwd, vmap

from torchekf.filter import ExtendedKalmanFilter
from torchekf.lie import quaternion, se3, so3
from torchekf.lie_spaces import QuaternionSpace, SE3Space, SO3Space
from torchekf.manifolds import VectorSpace
from torchekf.models import DifferentialDrive
from torchekf.models.base import FunctionObservationModel, MotionModel
from torchekf.models.rigid_body import (
    PoseKinematics,
    QuaternionKinematics,
    RotationKinematics,
    SE3Odometry,
)
from torchekf.noise import DiagonalCovariance

BATCH_SHAPES = [(), (1,), (3, 2)]
MODELS = {
    "rotation": RotationKinematics,
    "quaternion": QuaternionKinematics,
    "pose": PoseKinematics,
    "odometry": SE3Odometry,
}
DT = 0.3
TOL = dict(atol=1e-10, rtol=0.0)


def random_state(model, batch, gen) -> torch.Tensor:
    space = model.state_space
    if isinstance(space, SE3Space):
        xi = torch.randn(*batch, 6, generator=gen)
        return SE3Space.from_matrix(se3.exp(xi))
    phi = 1.5 * torch.randn(*batch, 3, generator=gen)
    if isinstance(space, QuaternionSpace):
        return quaternion.exp(0.5 * phi)
    return SO3Space.from_matrix(so3.exp(phi))


def random_control(model, batch, gen, scale=1.0) -> torch.Tensor:
    """Rates with |ω| τ (or |ω| for odometry) of order 1, below π."""
    u = torch.randn(*batch, model.control_dim, generator=gen)
    u[..., -3:] = u[..., -3:] / u[..., -3:].norm(dim=-1, keepdim=True)
    u[..., -3:] *= 2.5 * torch.rand(*batch, 1, generator=gen)
    if not isinstance(model, SE3Odometry):
        u[..., -3:] /= DT
    return scale * u


def tangent_fd(model, x, u, dt, eps=1e-6) -> torch.Tensor:
    """F by central differences of local(f(x), f(x ⊕ δ)) over δ (batched)."""
    space = model.state_space
    y0 = model(x, u, dt)
    zero = torch.zeros(*x.shape[:-1], space.tangent_dim)
    return central_difference(
        lambda d: space.local(y0, model(space.retract(x, d), u, dt)), zero, eps
    )


def control_fd(model, x, u, dt, eps=1e-6) -> torch.Tensor:
    space = model.state_space
    y0 = model(x, u, dt)
    return central_difference(lambda v: space.local(y0, model(x, v, dt)), u, eps)


def planar_pose(pose: torch.Tensor) -> torch.Tensor:
    """(x, y, θ) → SE3Space point of the pose in the plane z = 0."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    o, i = torch.zeros_like(c), torch.ones_like(c)
    R = torch.stack([c, -s, o, s, c, o, o, o, i], -1).reshape(*pose.shape[:-1], 3, 3)
    p = torch.stack([pose[..., 0], pose[..., 1], o], -1)
    return SE3Space.from_rotation_translation(R, p)


# ---------------------------------------------------------------- values


def test_values_by_hand():
    """A quarter turn about z in τ = 1: R = Rz(90°), q = (cos 45°, 0, 0, sin 45°); with
    v = (1, 0, 0) the origin ends at (2/π, 2/π, 0), the end of a quarter circle."""
    w = torch.tensor([0.0, 0.0, math.pi / 2])
    rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    eye9 = SO3Space.from_matrix(torch.eye(3))
    torch.testing.assert_close(RotationKinematics()(eye9, w, 1.0), SO3Space.from_matrix(rz))
    q = QuaternionKinematics()(torch.tensor([1.0, 0.0, 0.0, 0.0]), w, 1.0)
    h = math.sqrt(0.5)
    torch.testing.assert_close(q, torch.tensor([h, 0.0, 0.0, h]))
    zeta = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2])
    T = PoseKinematics()(SE3Space.from_matrix(torch.eye(4)), zeta, 1.0)
    torch.testing.assert_close(SE3Space.rotation(T), rz)
    torch.testing.assert_close(SE3Space.translation(T), torch.tensor([2 / math.pi, 2 / math.pi, 0]))


def test_body_frame_rates():
    """ω is in the body frame: R⁺ = R exp(τ ω^), not exp(τ ω^) R."""
    gen = torch.Generator().manual_seed(0)
    R = so3.exp(torch.randn(3, generator=gen))
    w = torch.randn(3, generator=gen)
    out = SO3Space.to_matrix(RotationKinematics()(SO3Space.from_matrix(R), w, DT))
    torch.testing.assert_close(out, R @ so3.exp(DT * w), **TOL)
    assert (out - so3.exp(DT * w) @ R).abs().max() > 1e-3


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_quaternion_and_matrix_kinematics_agree(batch):
    gen = torch.Generator().manual_seed(1)
    rot, quat = RotationKinematics(), QuaternionKinematics()
    q = random_state(quat, batch, gen)
    R = SO3Space.from_matrix(QuaternionSpace.to_matrix(q))
    for _ in range(25):  # a chain of steps with changing rates
        w = random_control(rot, batch, gen)
        q, R = quat(q, w, DT), rot(R, w, DT)
    torch.testing.assert_close(QuaternionSpace.to_matrix(q), SO3Space.to_matrix(R), **TOL)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(batch), **TOL)
    # and the error states agree: the same F for the same ω
    w = random_control(rot, batch, gen)
    torch.testing.assert_close(quat.jacobian(q, w, DT)[1], rot.jacobian(R, w, DT)[1], **TOL)


def test_pose_kinematics_reproduces_differential_drive():
    """ζ = (v, 0, 0, 0, 0, ω) is the exact planar unicycle step embedded in SE(3)."""
    gen = torch.Generator().manual_seed(2)
    n = 64
    pose = torch.stack(
        [
            4 * torch.randn(n, generator=gen),
            4 * torch.randn(n, generator=gen),
            (2 * torch.rand(n, generator=gen) - 1) * math.pi,
        ],
        -1,
    )
    pose[:4, 2] = torch.tensor([math.pi, -math.pi + 1e-9, 3.1, 0.0])  # wrapping
    v = 2 * torch.randn(n, generator=gen)
    w = 3 * torch.randn(n, generator=gen)
    w[4:8] = 0.0
    w[8] = 1e-9
    control = torch.stack([v, w], -1)
    zeta = torch.zeros(n, 6)
    zeta[:, 0], zeta[:, 5] = v, w
    for dt in (0.05, 0.5):
        expected = planar_pose(DifferentialDrive("exact")(pose, control, dt))
        torch.testing.assert_close(PoseKinematics()(planar_pose(pose), zeta, dt), expected, **TOL)


def test_pose_rotation_block_is_rotation_kinematics():
    gen = torch.Generator().manual_seed(3)
    pose = PoseKinematics()
    x = random_state(pose, (5,), gen)
    zeta = random_control(pose, (5,), gen)
    R = RotationKinematics()(SO3Space.from_matrix(SE3Space.rotation(x)), zeta[:, 3:], DT)
    out = pose(x, zeta, DT)
    torch.testing.assert_close(SO3Space.from_matrix(SE3Space.rotation(out)), R, **TOL)


def test_odometry_composes_relative_poses():
    """x_{t+1} = x_t u_t, so x_N = x_0 u_0 u_1 … u_{N−1} reproduces the true trajectory."""
    gen = torch.Generator().manual_seed(4)
    odo, pose = SE3Odometry(), PoseKinematics()
    truth = [random_state(odo, (2,), gen)]
    for _ in range(20):
        truth.append(pose(truth[-1], random_control(pose, (2,), gen), DT))
    x = truth[0]
    for a, b in zip(truth[:-1], truth[1:]):
        u = SE3Odometry.control_from_poses(a, b)
        x = odo(x, u, DT)
        torch.testing.assert_close(x, b, atol=1e-9, rtol=0)
    # dt is ignored, and one odometry step with ξ = τζ is one kinematics step with ζ
    zeta = random_control(pose, (2,), gen)
    torch.testing.assert_close(odo(x, DT * zeta, 7.0), pose(x, zeta, DT), **TOL)
    torch.testing.assert_close(odo(x, DT * zeta), odo(x, DT * zeta, 0.1), **TOL)
    u = SE3Space.to_matrix(odo(SE3Space.from_matrix(torch.eye(4)), DT * zeta))
    torch.testing.assert_close(
        SE3Space.to_matrix(odo(x, DT * zeta)), SE3Space.to_matrix(x) @ u, **TOL
    )


# ---------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("name", MODELS)
def test_analytic_jacobian_matches_autodiff_and_finite_differences(name, batch):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(5)
    x, u = random_state(model, batch, gen), random_control(model, batch, gen)
    nxt, jac = model.jacobian(x, u, DT)
    d = model.state_space.tangent_dim
    assert nxt.shape == (*batch, model.state_space.dim) and jac.shape == (*batch, d, d)
    torch.testing.assert_close(nxt, model(x, u, DT), rtol=0, atol=0)
    generic_next, generic = MotionModel.jacobian(model, x, u, DT)
    torch.testing.assert_close(generic_next, nxt, **TOL)
    torch.testing.assert_close(jac, generic, **TOL)
    torch.testing.assert_close(jac, tangent_fd(model, x, u, DT), atol=1e-7, rtol=0)


@pytest.mark.parametrize("name", MODELS)
def test_control_jacobian_matches_autodiff_and_finite_differences(name):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(6)
    x, u = random_state(model, (4,), gen), random_control(model, (4,), gen)
    space = model.state_space
    G = model.control_jacobian(x, u, DT)
    assert G.shape == (4, space.tangent_dim, model.control_dim)

    def moved(x1, u1, n):
        return space.local(model(x1, u1, DT), model(x1, u1 + n, DT))

    auto = vmap(jacfwd(moved, argnums=2))(x, u, torch.zeros_like(u))
    torch.testing.assert_close(G, auto, **TOL)
    torch.testing.assert_close(G, control_fd(model, x, u, DT), atol=1e-7, rtol=0)


@pytest.mark.parametrize("name", MODELS)
def test_state_and_control_batches_broadcast(name):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(7)
    x, u = random_state(model, (), gen), random_control(model, (3,), gen)
    nxt, jac = model.jacobian(x, u, DT)
    assert nxt.shape == (3, model.state_space.dim)
    assert jac.shape == (3, model.state_space.tangent_dim, model.state_space.tangent_dim)
    assert model.control_jacobian(x, u, DT).shape[0] == 3


@pytest.mark.parametrize("name", MODELS)
def test_batched_equals_loop(name):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(8)
    x, u = random_state(model, (6,), gen), random_control(model, (6,), gen)
    nxt, jac = model.jacobian(x, u, DT)
    G = model.control_jacobian(x, u, DT)
    for b in range(6):
        one_next, one_jac = model.jacobian(x[b], u[b], DT)
        torch.testing.assert_close(nxt[b], one_next, **TOL)
        torch.testing.assert_close(jac[b], one_jac, **TOL)
        torch.testing.assert_close(G[b], model.control_jacobian(x[b], u[b], DT), **TOL)
        torch.testing.assert_close(model(x[b], u[b], DT), nxt[b], **TOL)


@pytest.mark.parametrize("name", MODELS)
def test_gradcheck_with_respect_to_the_control(name):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(9)
    x = random_state(model, (2,), gen)
    u = random_control(model, (2,), gen).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: model(x, v, DT), (u,))
    assert torch.autograd.gradcheck(lambda v: model.jacobian(x, v, DT)[1], (u,))
    assert torch.autograd.gradcheck(lambda v: model.control_jacobian(x, v, DT), (u,))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, math.pi - 1e-6, math.pi, math.pi + 1e-6])
@pytest.mark.parametrize("name", MODELS)
def test_finite_values_and_gradients_at_zero_and_near_pi(name, angle):
    """|ω|τ at 0 (F = I, G = τI) and around π: values, Jacobians and gradients stay finite,
    and the analytic F still equals the generic path."""
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(10)
    x = random_state(model, (2,), gen)
    tau = 1.0 if isinstance(model, SE3Odometry) else DT
    axis = torch.tensor([[0.0, 0.0, 1.0], [1.0, -2.0, 0.5]])
    w = angle / tau * axis / axis.norm(dim=-1, keepdim=True)
    u = w if model.control_dim == 3 else torch.cat([torch.tensor([[0.5, -1.0, 2.0]] * 2), w], -1)
    u.requires_grad_(True)
    nxt, jac = model.jacobian(x, u, DT)
    G = model.control_jacobian(x, u, DT)
    for t in (nxt, jac, G):
        assert torch.isfinite(t).all()
        (grad,) = torch.autograd.grad(t.sum(), u, retain_graph=True)
        assert torch.isfinite(grad).all()
    torch.testing.assert_close(jac, MotionModel.jacobian(model, x, u.detach(), DT)[1], **TOL)
    if angle == 0.0:
        d = model.state_space.tangent_dim
        eye = torch.eye(d).expand(2, d, d)
        if model.control_dim == 3:
            torch.testing.assert_close(jac, eye, **TOL)
        torch.testing.assert_close(G[..., 3:, 3:] if d == 6 else G, tau * eye[..., :3, :3], **TOL)


# ---------------------------------------------------------------- interface


@pytest.mark.parametrize("name", MODELS)
def test_attributes_and_spec(name):
    model = MODELS[name]()
    space = model.state_space
    assert len(model.tangent_names) == space.tangent_dim
    assert (space.dim, space.tangent_dim) in ((9, 3), (4, 3), (12, 6))
    again = model_from_spec(model.spec())
    assert type(again) is type(model)
    gen = torch.Generator().manual_seed(13)
    x, u = random_state(model, (3,), gen), random_control(model, (3,), gen)
    torch.testing.assert_close(
        model_outputs(again, x, u, DT), model_outputs(model, x, u, DT), rtol=0, atol=0
    )
    if space.tangent_dim == 6:
        assert model.position_indices == (0, 1, 2)


@pytest.mark.parametrize("name", MODELS)
def test_wrong_control_size_raises(name):
    model = MODELS[name]()
    gen = torch.Generator().manual_seed(11)
    x = random_state(model, (), gen)
    bad = torch.zeros(model.control_dim + 1)
    with pytest.raises(ValueError, match=rf"control must have shape \(\*B, {model.control_dim}\)"):
        model(x, bad, DT)
    with pytest.raises(ValueError, match="control must have shape"):
        model.jacobian(x, bad, DT)
    with pytest.raises(ValueError, match="must have shape"):
        model(torch.zeros(model.state_space.dim + 1), torch.zeros(model.control_dim), DT)


def test_extended_kalman_filter_on_se3_with_a_position_sensor():
    """predict/update/log-likelihood run, stay finite and differentiable on SE3Space."""
    gen = torch.Generator().manual_seed(12)
    motion = PoseKinematics()
    gps = FunctionObservationModel(
        lambda x: SE3Space.translation(x)[None], SE3Space(), VectorSpace(3)
    )
    q = DiagonalCovariance([0.02, 0.02, 0.02, 0.01, 0.01, 0.01])
    r = DiagonalCovariance([0.1, 0.1, 0.1])
    ekf = ExtendedKalmanFilter(motion, q, {"gps": gps}, {"gps": r})
    batch, steps = 3, 15
    controls = torch.zeros(batch, steps, 6)
    controls[..., 0] = 1.0
    controls[..., 5] = 0.4
    x = random_state(motion, (batch,), gen)
    truth = []
    for t in range(steps):
        x = motion(x, controls[:, t], 0.1)
        truth.append(x)
    states = torch.stack(truth, 1)
    z = SE3Space.translation(states)[:, :, None] + 0.1 * torch.randn(
        batch, steps, 1, 3, generator=gen
    )
    z[:, 3] = math.nan  # a missing measurement
    mean0 = SE3Space().retract(states[:, 0], 0.05 * torch.randn(batch, 6, generator=gen))
    cov0 = 0.01 * torch.eye(6).expand(batch, 6, 6).clone()
    res = ekf(controls, {"gps": z}, mean0, cov0, 0.1)
    assert res.mean.shape == (batch, steps, 12) and res.cov.shape == (batch, steps, 6, 6)
    for t in (res.mean, res.cov, res.log_likelihood, res.nis):
        assert torch.isfinite(t).all()
    assert (res.count[:, 3] == 0).all() and (res.count[:, 4] == 3).all()
    R = SE3Space.rotation(res.mean)
    torch.testing.assert_close(R @ R.mT, torch.eye(3).expand_as(R), atol=1e-12, rtol=0)
    assert torch.linalg.eigvalsh(res.cov).min() > 0
    res.log_likelihood.sum().backward()
    for p in ekf.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()
