"""The linear motion models against their definitions: ``ConstantVelocity`` (p⁺ = p + τ v,
v⁺ = v) and ``LinearMotion`` (x⁺ = F x + B u) by hand and against autodiff, the EKF with
``LinearMotion`` and control inputs against a textbook Kalman filter written here in
numpy, spec round trips and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import model_from_spec, model_outputs
from torch.func import jacfwd

from torchekf.filter import ExtendedKalmanFilter
from torchekf.models import ConstantVelocity, LinearMotion, LinearObservation
from torchekf.noise import FullCovariance

DT = 0.3


def textbook_kf(F, B, H, Q, R, x0, P0, us, zs, present):
    """Covariance-form KF with inputs in numpy: x⁻ = F x + B u, P⁻ = F P Fᵀ + Q, gain by a
    linear solve, Joseph update. Returns means, covariances, log-likelihoods and NIS per step.
    """
    x, P = x0.copy(), P0.copy()
    out = {"mean": [], "cov": [], "log_likelihood": [], "nis": []}
    for u, z, ok in zip(us, zs, present):
        x = F @ x + B @ u
        P = F @ P @ F.T + Q
        ll = nis = 0.0
        if ok:
            y = z - H @ x
            S = H @ P @ H.T + R
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ y
            A = np.eye(len(x)) - K @ H
            P = A @ P @ A.T + K @ R @ K.T
            nis = y @ np.linalg.solve(S, y)
            ll = -0.5 * (nis + np.linalg.slogdet(S)[1] + len(y) * math.log(2 * math.pi))
        for key, value in zip(out, (x, P, ll, nis)):
            out[key].append(value)
    return {k: np.array(v) for k, v in out.items()}


def test_constant_velocity_by_hand_and_against_autodiff():
    """Three axes: p⁺ = p + τ v and v⁺ = v; the control (du = 1) is ignored."""
    model = ConstantVelocity(3)
    x = torch.tensor([1.0, -2.0, 0.5, 0.4, 0.0, -1.5])
    expected = torch.tensor([1.0 + DT * 0.4, -2.0, 0.5 - DT * 1.5, 0.4, 0.0, -1.5])
    torch.testing.assert_close(model(x, torch.tensor([7.0]), DT), expected, rtol=0, atol=1e-15)
    assert model.control_dim == 1 and model.state_space.dim == 6
    assert model.tangent_names == ("px", "py", "pz", "vx", "vy", "vz")
    assert model.position_indices == (0, 1, 2)
    gen = torch.Generator().manual_seed(0)
    xs = torch.randn(4, 6, generator=gen)
    nxt, F = model.jacobian(xs, torch.randn(4, 1, generator=gen), DT)

    def definition(s):
        return torch.cat((s[:3] + DT * s[3:], s[3:]))

    for b in range(4):
        torch.testing.assert_close(nxt[b], definition(xs[b]), rtol=0, atol=1e-15)
        torch.testing.assert_close(F[b], jacfwd(definition)(xs[b]), rtol=0, atol=1e-15)


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_linear_motion_by_hand_and_jacobian(batch):
    gen = torch.Generator().manual_seed(1)
    F = torch.randn(3, 3, generator=gen)
    B = torch.randn(3, 2, generator=gen)
    model = LinearMotion(F.tolist(), B.tolist())
    assert model.control_dim == 2 and model.state_space.dim == 3
    x = torch.randn(*batch, 3, generator=gen)
    u = torch.randn(*batch, 2, generator=gen)
    expected = np.einsum("ij,...j->...i", F.numpy(), x.numpy()) + np.einsum(
        "ij,...j->...i", B.numpy(), u.numpy()
    )
    np.testing.assert_allclose(model(x, u, DT).numpy(), expected, rtol=0, atol=1e-14)
    nxt, jac = model.jacobian(x, u, DT)
    np.testing.assert_allclose(nxt.numpy(), expected, rtol=0, atol=1e-14)
    assert jac.shape == (*batch, 3, 3)
    torch.testing.assert_close(jac, F.expand(*batch, 3, 3), rtol=0, atol=0)
    no_input = LinearMotion(F)
    assert no_input.control_dim == 1
    torch.testing.assert_close(
        no_input(x, torch.randn(*batch, 1, generator=gen), DT),
        (F @ x[..., None])[..., 0],
        rtol=0,
        atol=1e-14,
    )


def test_ekf_with_linear_motion_and_inputs_equals_the_textbook_kalman_filter():
    """A coupled F, a control matrix B, masked and NaN measurements: the EKF is the KF."""
    gen = torch.Generator().manual_seed(2)
    batch, steps = 3, 25
    F = torch.tensor([[0.9, 0.2, 0.0], [-0.1, 0.95, 0.1], [0.0, 0.05, 0.8]])
    B = torch.tensor([[0.1, 0.0], [0.0, 0.2], [0.3, -0.1]])
    H = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, -0.3]])
    q = FullCovariance(torch.tensor([[0.04, 0.01, 0.0], [0.01, 0.03, 0.005], [0.0, 0.005, 0.02]]))
    r = FullCovariance(torch.tensor([[0.2, 0.05], [0.05, 0.1]]))
    ekf = ExtendedKalmanFilter(LinearMotion(F, B), q, {"pos": LinearObservation(H)}, {"pos": r})
    controls = torch.randn(batch, steps, 2, generator=gen)
    z = torch.randn(batch, steps, 1, 2, generator=gen)
    mask = torch.rand(batch, steps, 1, generator=gen) > 0.3
    z[1, 4] = math.nan
    x0 = torch.randn(batch, 3, generator=gen)
    a = torch.randn(batch, 3, 3, generator=gen)
    p0 = a @ a.mT + 0.5 * torch.eye(3)
    with torch.no_grad():
        res = ekf(controls, {"pos": z}, x0, p0, DT, {"pos": mask})
        Q, R = q.matrix().numpy(), r.matrix().numpy()
    for b in range(batch):
        present = (mask[b, :, 0] & torch.isfinite(z[b, :, 0]).all(-1)).numpy()
        assert present.any() and not present.all()
        ref = textbook_kf(
            F.numpy(),
            B.numpy(),
            H.numpy(),
            Q,
            R,
            x0[b].numpy(),
            p0[b].numpy(),
            controls[b].numpy(),
            z[b, :, 0].numpy(),
            present,
        )
        for key, value in ref.items():
            np.testing.assert_allclose(
                getattr(res, key)[b].numpy(), value, rtol=0, atol=1e-10, err_msg=key
            )


def test_spec_round_trips_rebuild_the_same_models():
    gen = torch.Generator().manual_seed(3)
    F = torch.randn(4, 4, generator=gen)
    B = torch.randn(4, 2, generator=gen)
    x = torch.randn(3, 4, generator=gen)
    for model, u in (
        (LinearMotion(F, B), torch.randn(3, 2, generator=gen)),
        (ConstantVelocity(2), torch.zeros(3, 1)),
    ):
        again = model_from_spec(model.spec())
        assert type(again) is type(model)
        torch.testing.assert_close(
            model_outputs(again, x, u, DT), model_outputs(model, x, u, DT), rtol=0, atol=0
        )
    obs = LinearObservation(torch.randn(2, 4, generator=gen))
    torch.testing.assert_close(
        model_outputs(model_from_spec(obs.spec()), x), model_outputs(obs, x), rtol=0, atol=0
    )


def test_bad_arguments():
    with pytest.raises(ValueError, match="transition must be square"):
        LinearMotion(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="control_matrix must have 2 rows"):
        LinearMotion(torch.eye(2), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="transition must be finite"):
        LinearMotion([[1.0, math.nan], [0.0, 1.0]])
    with pytest.raises(ValueError, match="transition must be a matrix"):
        LinearMotion([1.0, 2.0])
    with pytest.raises(ValueError, match="num_axes must be a positive integer"):
        ConstantVelocity(0)
