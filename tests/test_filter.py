"""The EKF core against independent references: the exact Kalman filter, a naive
per-sample EKF, a loop over the batch; gradients, masks, NaN safety and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import camera_data, camera_filter
from helpers import run_camera as run

from torchekf.filter import ExtendedKalmanFilter, predict, update
from torchekf.manifolds import VectorSpace, wrap_angle
from torchekf.models import (
    ConstantVelocity,
    DifferentialDrive,
    FunctionMotionModel,
    FunctionObservationModel,
    LinearObservation,
)
from torchekf.noise import DiagonalCovariance, FullCovariance

# ---------------------------------------------------------------- references


def reference_kalman_filter(F, H, Q, R, x0, P0, zs, present):
    """Textbook KF in numpy: covariance form, gain by a linear solve, Joseph update."""
    x, P = x0.copy(), P0.copy()
    means, covs, lls = [], [], []
    n = x.shape[0]
    for z, ok in zip(zs, present):
        x = F @ x
        P = F @ P @ F.T + Q
        ll = 0.0
        if ok:
            y = z - H @ x
            S = H @ P @ H.T + R
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ y
            A = np.eye(n) - K @ H
            P = A @ P @ A.T + K @ R @ K.T
            _, logdet = np.linalg.slogdet(S)
            ll = -0.5 * (y @ np.linalg.solve(S, y) + logdet + len(y) * math.log(2 * math.pi))
        means.append(x)
        covs.append(P)
        lls.append(ll)
    return np.array(means), np.array(covs), np.array(lls)


def naive_camera_ekf(ekf, controls, z, mask, x0, P0, dt):
    """An independently written EKF for one sequence of the camera scenario.

    Own motion and projection formulas, Jacobians by torch.autograd.functional on a
    single sample, all measured landmarks stacked into one vector, gain by a dense
    solve, Joseph form. A measured landmark whose predicted depth is not beyond the
    minimum depth (behind the camera) is left out.

    Returns:
        dict with ``mean (T, 3)``, ``cov (T, 3, 3)``, ``log_likelihood (T,)``, ``nis (T,)``,
        ``innovation (T, K, 3)`` and the per-block ``innovation_cov`` S_k = H_k P⁻ H_kᵀ + R
        ``(T, K, 3, 3)`` (zero for the blocks not used), ``used (T, K)``.
    """
    cam = ekf.sensors["camera"]
    Q = ekf.process_noise.matrix().detach()
    R = ekf.measurement_noise["camera"].matrix().detach()
    fx, fy, cx, cy, s = cam.intrinsics.values().detach().tolist()
    M = cam.extrinsic
    lms = cam.landmarks

    def f(x, u):
        v, w = u
        a = w * dt / 2
        sinc = torch.sin(a) / a if abs(float(a)) > 0 else torch.ones(())
        return torch.stack(
            (
                x[0] + v * dt * sinc * torch.cos(x[2] + a),
                x[1] + v * dt * sinc * torch.sin(x[2] + a),
                x[2] + w * dt,
            )
        )

    def h(x, k):
        c, sn = torch.cos(x[2]), torch.sin(x[2])
        world_to_robot = torch.stack(
            (
                torch.stack((c, sn, -c * x[0] - sn * x[1])),
                torch.stack((-sn, c, sn * x[0] - c * x[1])),
            )
        )
        p = lms[k]
        pr = torch.cat((world_to_robot[:, :2] @ p[:2] + world_to_robot[:, 2], p[2:3]))
        pc = M[:3, :3] @ pr + M[:3, 3]
        return torch.stack(((fx * pc[0] + s * pc[1]) / pc[2] + cx, fy * pc[1] / pc[2] + cy, pc[2]))

    x, P = x0.clone(), P0.clone()
    num = lms.shape[0]
    steps = controls.shape[0]
    out = {
        "mean": torch.zeros(steps, 3),
        "cov": torch.zeros(steps, 3, 3),
        "log_likelihood": torch.zeros(steps),
        "nis": torch.zeros(steps),
        "innovation": torch.zeros(steps, num, 3),
        "innovation_cov": torch.zeros(steps, num, 3, 3),
        "used": torch.zeros(steps, num, dtype=torch.bool),
    }
    for t in range(steps):
        F = torch.autograd.functional.jacobian(lambda xx, u=controls[t]: f(xx, u), x)
        x = f(x, controls[t])
        x[2] = wrap_angle(x[2])
        P = F @ P @ F.T + Q
        ks = [k for k in range(num) if mask[t, k] and float(h(x, k)[2]) > cam.depth_range[0]]
        if ks:
            blocks = [torch.autograd.functional.jacobian(lambda xx, k=k: h(xx, k), x) for k in ks]
            Hs = torch.cat(blocks)
            ys = [z[t, k] - h(x, k) for k in ks]
            y = torch.cat(ys)
            for k, Hk, yk in zip(ks, blocks, ys):
                out["innovation"][t, k] = yk
                out["innovation_cov"][t, k] = Hk @ P @ Hk.T + R
                out["used"][t, k] = True
            Rb = torch.block_diag(*[R] * len(ks))
            S = Hs @ P @ Hs.T + Rb
            K = torch.linalg.solve(S, Hs @ P).T
            x = x + K @ y
            x[2] = wrap_angle(x[2])
            A = torch.eye(3) - K @ Hs
            P = A @ P @ A.T + K @ Rb @ K.T
            nis = y @ torch.linalg.solve(S, y)
            out["nis"][t] = nis
            out["log_likelihood"][t] = -0.5 * (
                nis + torch.logdet(S) + len(y) * math.log(2 * math.pi)
            )
        out["mean"][t] = x
        out["cov"][t] = P
    return out


# ---------------------------------------------------------------- exactness


def linear_problem(batch=4, steps=30, seed=0):
    gen = torch.Generator().manual_seed(seed)
    q = FullCovariance(
        torch.tensor(
            [
                [0.02, 0.001, 0.0, 0.0],
                [0.001, 0.03, 0.0, 0.0],
                [0.0, 0.0, 0.1, 0.01],
                [0.0, 0.0, 0.01, 0.2],
            ]
        )
    )
    r = FullCovariance(torch.tensor([[0.3, 0.05], [0.05, 0.2]]))
    h = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.3, 1.0, 0.0, 0.2]])
    ekf = ExtendedKalmanFilter(ConstantVelocity(2), q, {"pos": LinearObservation(h)}, {"pos": r})
    z = (
        torch.randn(batch, steps, 1, 2, generator=gen)
        + torch.linspace(0, 3, steps)[None, :, None, None]
    )
    mask = torch.rand(batch, steps, 1, generator=gen) > 0.3
    z[0, 5] = float("nan")  # NaN counts as missing
    x0 = torch.randn(batch, 4, generator=gen)
    a = torch.randn(batch, 4, 4, generator=gen)
    p0 = a @ a.mT + 0.5 * torch.eye(4)
    return ekf, z, mask, x0, p0, h


def test_ekf_equals_exact_kalman_filter_on_linear_model():
    ekf, z, mask, x0, p0, h = linear_problem()
    dt = 0.1
    controls = torch.zeros(z.shape[0], z.shape[1], 1)
    res = ekf(controls, {"pos": z}, x0, p0, dt, {"pos": mask})
    # Constant velocity from its definition (p⁺ = p + τ v, v⁺ = v), not from the model.
    eye = np.eye(2)
    F = np.block([[eye, dt * eye], [np.zeros((2, 2)), eye]])
    Q = ekf.process_noise.matrix().detach().numpy()
    R = ekf.measurement_noise["pos"].matrix().detach().numpy()
    for b in range(z.shape[0]):
        present = (mask[b, :, 0] & torch.isfinite(z[b, :, 0]).all(-1)).numpy()
        m, P, ll = reference_kalman_filter(
            F, h.numpy(), Q, R, x0[b].numpy(), p0[b].numpy(), z[b, :, 0].numpy(), present
        )
        np.testing.assert_allclose(res.mean[b].detach().numpy(), m, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.cov[b].detach().numpy(), P, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.log_likelihood[b].detach().numpy(), ll, rtol=0, atol=1e-10)
    assert not res.masks["pos"][0, 5].any()


@pytest.mark.parametrize("full_r", [False, True])
def test_batched_ekf_equals_naive_per_sample_ekf(full_r):
    ekf = camera_filter(full_r=full_r, skew=1.5)
    data = camera_data(ekf, batch=3, steps=25)
    # Force a step with every measurement masked, and at step 3 one measured landmark
    # per sequence that is far behind the camera (depth < −2 m at the true pose, so
    # also at the estimate): valid() must drop it, as the reference does.
    data["mask_camera"][:, 7] = False
    assert data["mask_camera"].any(-1).float().mean() > 0.5
    cam = ekf.sensors["camera"]
    depth = cam(data["states"][:, 3])[..., 2]
    behind = depth.argmin(-1)
    assert (depth.min(-1).values < -2.0).all()
    rows = torch.arange(3)
    data["mask_camera"][rows, 3, behind] = True
    data["meas_camera"][rows, 3, behind] = torch.tensor([300.0, 200.0, 3.0])
    res = run(ekf, data)
    assert not res.masks["camera"][rows, 3, behind].any()  # measured, but not used
    for b in range(3):
        ref = naive_camera_ekf(
            ekf,
            data["controls"][b],
            data["meas_camera"][b],
            data["mask_camera"][b],
            data["initial_mean"][b],
            data["initial_cov"][b],
            0.1,
        )
        assert torch.equal(res.masks["camera"][b], ref["used"])
        torch.testing.assert_close(res.mean[b], ref["mean"], rtol=0, atol=1e-9)
        torch.testing.assert_close(res.cov[b], ref["cov"], rtol=0, atol=1e-10)
        torch.testing.assert_close(res.log_likelihood[b], ref["log_likelihood"], rtol=0, atol=1e-8)
        torch.testing.assert_close(res.nis[b], ref["nis"], rtol=0, atol=1e-8)
        torch.testing.assert_close(
            res.innovations["camera"][b], ref["innovation"], rtol=0, atol=1e-9
        )
        torch.testing.assert_close(
            res.innovation_covs["camera"][b], ref["innovation_cov"], rtol=1e-12, atol=1e-9
        )
    assert (res.log_likelihood[:, 7] == 0).all() and (res.count[:, 7] == 0).all()


def test_batched_equals_python_loop_over_batch():
    ekf = camera_filter()
    data = camera_data(ekf, batch=4, steps=15, seed=3)
    res = run(ekf, data)
    for b in range(4):
        one = {k: (v if v.ndim == 0 else v[b : b + 1]) for k, v in data.items()}
        single = run(ekf, one)
        torch.testing.assert_close(res.mean[b : b + 1], single.mean, rtol=0, atol=1e-12)
        torch.testing.assert_close(res.cov[b : b + 1], single.cov, rtol=0, atol=1e-12)
        torch.testing.assert_close(
            res.log_likelihood[b : b + 1], single.log_likelihood, rtol=0, atol=1e-11
        )
        torch.testing.assert_close(
            res.innovations["camera"][b : b + 1], single.innovations["camera"], rtol=0, atol=1e-10
        )


def test_compact_update_equals_full_update():
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=10, seed=4)
    cam, chol = ekf.sensors["camera"], ekf.measurement_noise["camera"].cholesky()
    mean, cov = data["initial_mean"], data["initial_cov"]
    for t in range(10):
        mean, cov = predict(
            mean, cov, ekf.motion, ekf.process_noise.matrix(), data["controls"][:, t], 0.1
        )
        a = update(mean, cov, cam, chol, data["meas_camera"][:, t], data["mask_camera"][:, t])
        b = update(
            mean,
            cov,
            cam,
            chol,
            data["meas_camera"][:, t],
            data["mask_camera"][:, t],
            compact=False,
        )
        for name in (
            "mean",
            "cov",
            "log_likelihood",
            "nis",
            "count",
            "innovation",
            "innovation_cov",
        ):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-11)
        assert torch.equal(a.used, b.used)
        mean, cov = a.mean, a.cov


@pytest.mark.parametrize("form", ["auto", "information", "covariance"])
def test_joint_update_equals_sequential_updates_when_linear(form):
    """With a linear H the joint block update equals sequential updates exactly (K·m = 6
    > d = 4: "auto" is the information form here)."""
    h = torch.tensor([[1.0, 0.0, 0.5, 0.0], [0.0, 1.0, 0.0, -0.2]])
    obs = FunctionObservationModel(
        lambda x: torch.stack((h @ x, 2.0 * h @ x, h @ x - 1.0)), VectorSpace(4), VectorSpace(2), 3
    )
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(2, 4, 4, generator=gen)
    P = a @ a.mT + torch.eye(4)
    x = torch.randn(2, 4, generator=gen)
    R = torch.tensor([[0.3, 0.1], [0.1, 0.4]])
    z = torch.randn(2, 3, 2, generator=gen)
    mask = torch.tensor([[True, False, True], [True, True, True]])
    joint = update(x, P, obs, torch.linalg.cholesky(R), z, mask, form=form)
    blocks = (h, 2.0 * h, h)
    offsets = (0.0, 0.0, -1.0)
    for b in range(2):
        xb, Pb, ll = x[b], P[b], torch.zeros(())
        for k in range(3):
            if not mask[b, k]:
                continue
            Hk = blocks[k]
            y = z[b, k] - (Hk @ xb + offsets[k])
            S = Hk @ Pb @ Hk.T + R
            K = torch.linalg.solve(S, Hk @ Pb).T
            xb = xb + K @ y
            Pb = (torch.eye(4) - K @ Hk) @ Pb @ (torch.eye(4) - K @ Hk).T + K @ R @ K.T
            ll = ll - 0.5 * (
                y @ torch.linalg.solve(S, y) + torch.logdet(S) + 2 * math.log(2 * math.pi)
            )
        torch.testing.assert_close(joint.mean[b], xb, rtol=0, atol=1e-12)
        torch.testing.assert_close(joint.cov[b], Pb, rtol=0, atol=1e-12)
        torch.testing.assert_close(joint.log_likelihood[b], ll, rtol=0, atol=1e-12)
    torch.testing.assert_close(joint.count, torch.tensor([4.0, 6.0]))


def test_covariance_and_information_forms_agree_with_masks_and_gradients():
    """Both update forms over a 10-step camera run (landmarks in and out of view, a
    sample with no measurement at a step): identical beliefs, likelihoods, NIS and
    innovation covariances, and identical gradients w.r.t. Q, R and the intrinsics."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=10, seed=5)
    mask = data["mask_camera"].clone()
    mask[1, 4] = False
    cam = ekf.sensors["camera"]
    outs, grads = {}, {}
    for form in ("information", "covariance"):
        ekf.zero_grad()
        chol = ekf.measurement_noise["camera"].cholesky()
        mean, cov, total, steps = data["initial_mean"], data["initial_cov"], 0.0, []
        for t in range(10):
            q = ekf.process_noise.matrix()
            mean, cov = predict(mean, cov, ekf.motion, q, data["controls"][:, t], 0.1)
            res = update(mean, cov, cam, chol, data["meas_camera"][:, t], mask[:, t], form=form)
            mean, cov = res.mean, res.cov
            total = total + res.log_likelihood.sum()
            steps.append(res)
        total.backward()
        outs[form] = steps
        grads[form] = {n: p.grad.clone() for n, p in ekf.named_parameters()}
    assert (mask.sum(-1) > 1).any()  # several blocks stacked in the covariance form
    for a, b in zip(outs["information"], outs["covariance"]):
        for name in ("mean", "cov", "log_likelihood", "nis", "count", "innovation_cov"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-10)
    for name, g in grads["information"].items():
        torch.testing.assert_close(g, grads["covariance"][name], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="form must be 'auto', 'information' or 'covariance'"):
        update(mean, cov, cam, chol, data["meas_camera"][:, 0], form="joseph")
    with torch.no_grad():
        runs = [run(ekf, data, update_form=form) for form in ("information", "covariance")]
    for name in ("mean", "cov", "log_likelihood", "nis"):
        a, b = (getattr(r, name) for r in runs)
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_auto_form_follows_the_measured_scalars_and_empty_steps_are_skipped(monkeypatch):
    """ "auto" takes the covariance form when K'·m < d and the information form otherwise;
    a step where no sample measures returns the prior belief, as a fully masked sample
    of a measured step does."""
    import torchekf.filter as core

    calls = []
    for name in ("_covariance_form", "_information_form"):
        original = getattr(core, name)

        def counted(*args, _name=name, _original=original):
            calls.append(_name)
            return _original(*args)

        monkeypatch.setattr(core, name, counted)
    gen = torch.Generator().manual_seed(3)
    a = torch.randn(2, 4, 4, generator=gen)
    P = a @ a.mT + torch.eye(4)
    x = torch.randn(2, 4, generator=gen)
    chol_r = torch.eye(2) * 0.5
    gps = LinearObservation(torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]))
    z = torch.randn(2, 1, 2, generator=gen)
    one = update(x, P, gps, chol_r, z, torch.tensor([[True], [False]]))
    assert calls == ["_covariance_form"]  # K'·m = 2 < d = 4
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=1, seed=6)
    cam = ekf.sensors["camera"]
    assert data["mask_camera"][:, 0].any()
    update(
        data["initial_mean"],
        data["initial_cov"],
        cam,
        ekf.measurement_noise["camera"].cholesky(),
        data["meas_camera"][:, 0],
        data["mask_camera"][:, 0],
    )
    assert calls[1:] == ["_information_form"]  # K'·m ≥ 3 = d
    none = update(x, P, gps, chol_r, z, torch.zeros(2, 1, dtype=torch.bool))
    assert len(calls) == 2  # skipped: no form ran
    for res in (none, one):
        torch.testing.assert_close(res.mean[1], x[1], rtol=0, atol=0)
        torch.testing.assert_close(res.cov[1], P[1], rtol=0, atol=1e-15)
        assert res.log_likelihood[1] == 0 and res.nis[1] == 0 and res.count[1] == 0
    torch.testing.assert_close(none.mean, x, rtol=0, atol=0)
    assert not none.used.any() and (none.innovation == 0).all()


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("form", ["information", "covariance"])
def test_gradcheck_through_predict_and_update_wrt_q_r_intrinsics(form):
    ekf = camera_filter(num_landmarks=8)
    data = camera_data(ekf, batch=2, steps=3, seed=1)
    cam = ekf.sensors["camera"]
    q_param = ekf.process_noise.log_std
    r_param = ekf.measurement_noise["camera"].log_std

    def fn(log_q, log_r, focal, center):
        # Functional re-binding keeps gradcheck's inputs in the graph.
        q = torch.diag_embed((ekf.process_noise.min_std + torch.exp(log_q)) ** 2)
        chol_r = torch.diag_embed(ekf.measurement_noise["camera"].min_std + torch.exp(log_r))
        cam.intrinsics.focal_scale = focal
        cam.intrinsics.center_offset = center
        mean, cov = data["initial_mean"], data["initial_cov"]
        total = 0.0
        for t in range(3):
            mean, cov = predict(mean, cov, ekf.motion, q, data["controls"][:, t], 0.1)
            res = update(
                mean,
                cov,
                cam,
                chol_r,
                data["meas_camera"][:, t],
                data["mask_camera"][:, t],
                form=form,
            )
            mean, cov = res.mean, res.cov
            total = total + res.log_likelihood.sum()
        return total, mean, cov

    del cam.intrinsics.focal_scale, cam.intrinsics.center_offset
    inputs = (
        q_param.detach().clone().requires_grad_(),
        r_param.detach().clone().requires_grad_(),
        torch.tensor([0.01, -0.02], requires_grad=True),
        torch.tensor([0.03, 0.05], requires_grad=True),
    )
    assert data["mask_camera"].any()
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradients_reach_every_parameter_through_the_module():
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=10)
    loss = -run(ekf, data).log_likelihood.sum()
    loss.backward()
    for name, p in ekf.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


# ---------------------------------------------------------------- NaN safety


def test_no_nan_when_landmarks_leave_view_steps_masked_omega_zero_behind_camera():
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=30)
    data["controls"][:, :, 1] = 0.0  # ω = 0 exactly
    data["controls"][0, :, 0] = 0.0  # and v = 0 for one robot
    data["mask_camera"][:, 10:13] = False  # every measurement of some steps masked
    data["meas_camera"][:, 10:13] = float("nan")
    # A measured landmark that is behind the camera in the estimate.
    cam = ekf.sensors["camera"]
    behind = ~cam.valid(data["initial_mean"])
    assert behind.any()
    k = int(behind[0].nonzero()[0])
    data["mask_camera"][0, 0, k] = True
    data["meas_camera"][0, 0, k] = torch.tensor([300.0, 200.0, 3.0])
    res = run(ekf, data)
    for t in (
        res.mean,
        res.cov,
        res.log_likelihood,
        res.nis,
        res.innovations["camera"],
        res.innovation_covs["camera"],
    ):
        assert torch.isfinite(t).all()
    assert not res.masks["camera"][0, 0, k]
    (-res.log_likelihood.sum()).backward()
    for p in ekf.parameters():
        assert torch.isfinite(p.grad).all()


def test_no_nan_in_float32_over_long_sequence():
    torch.set_default_dtype(torch.float32)
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=300)
    res = run(ekf, data)
    (-res.log_likelihood.sum()).backward()
    assert torch.isfinite(res.mean).all() and torch.isfinite(res.cov).all()
    assert all(torch.isfinite(p.grad).all() for p in ekf.parameters())


# ---------------------------------------------------------------- manifolds and generic path


def test_angle_residual_wraps():
    """A heading measurement of 359° against a prediction of 0° is an innovation of −1°."""
    space = VectorSpace(3, angle_indices=(2,))
    obs = FunctionObservationModel(lambda x: x[2:3][None], space, VectorSpace(1, (0,)), 1)
    x = torch.zeros(1, 3)
    P = torch.eye(3)[None] * 0.01
    z = torch.full((1, 1, 1), math.radians(359.0))
    res = update(x, P, obs, torch.eye(1) * 0.1, z)
    torch.testing.assert_close(res.innovation[0, 0, 0], torch.tensor(math.radians(-1.0)))
    assert res.mean[0, 2] < 0


def test_generic_autodiff_jacobians_match_analytic_models():
    dd = DifferentialDrive()
    generic = FunctionMotionModel(lambda x, u, dt: dd(x, u, dt), 3, 2, dd.state_space)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(5, 3, generator=gen)
    u = torch.randn(5, 2, generator=gen)
    u[0, 1] = 0.0
    a, fa = dd.jacobian(x, u, 0.1)
    b, fb = generic.jacobian(x, u, 0.1)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-14)
    torch.testing.assert_close(fa, fb, rtol=0, atol=1e-12)
    cam = camera_filter().sensors["camera"]
    obs = FunctionObservationModel(lambda s: cam(s), cam.state_space, cam.measurement_space, 12)
    za, ha = cam.jacobian(x)
    zb, hb = obs.jacobian(x)
    keep = cam.valid(x)
    torch.testing.assert_close(za, zb, rtol=0, atol=1e-10)
    torch.testing.assert_close(ha[keep], hb[keep], rtol=1e-10, atol=1e-9)


def test_generic_jacobian_is_per_sample_not_across_batch():
    """Each sample's Jacobian depends on that sample only (no (B, m, B, n) mixing)."""
    model = FunctionMotionModel(lambda x, u, dt: x + dt * torch.sin(x) * u[0], 2, 1)
    x = torch.tensor([[0.1, 0.2], [1.0, 2.0], [3.0, -1.0]])
    u = torch.ones(3, 1)
    _, jac = model.jacobian(x, u, 0.5)
    assert jac.shape == (3, 2, 2)
    torch.testing.assert_close(jac, torch.diag_embed(1 + 0.5 * torch.cos(x)))


# ---------------------------------------------------------------- bad input


def test_bad_inputs_get_clear_errors():
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=4)
    good = dict(
        controls=data["controls"],
        measurements={"camera": data["meas_camera"]},
        initial_mean=data["initial_mean"],
        initial_cov=data["initial_cov"],
        dt=0.1,
        masks={"camera": data["mask_camera"]},
    )

    def call(**changes):
        ekf(**{**good, **changes})

    with pytest.raises(ValueError, match=r"controls must have shape \(\*, \*, 2\)"):
        call(controls=data["controls"][..., :1])
    with pytest.raises(ValueError, match=r"initial_mean must have shape \(2, 3\).*got \(3, 3\)"):
        call(initial_mean=torch.zeros(3, 3))
    with pytest.raises(
        ValueError, match=r"measurements\['camera'\] must have shape \(2, 4, 12, 3\)"
    ):
        call(measurements={"camera": data["meas_camera"][:, :3]})
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        call(dt=0.0)
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        call(dt=-0.1)
    with pytest.raises(ValueError, match="initial_cov must be symmetric positive definite"):
        call(initial_cov=-data["initial_cov"])
    with pytest.raises(ValueError, match="unknown sensor"):
        call(measurements={"lidar": data["meas_camera"]})
    with pytest.raises(TypeError, match=r"masks\['camera'\] must be a bool tensor"):
        call(masks={"camera": data["mask_camera"].float()})
    with pytest.raises(ValueError, match="process_noise has dimension 2"):
        ExtendedKalmanFilter(
            DifferentialDrive(),
            DiagonalCovariance([1.0, 1.0]),
            dict(ekf.sensors),
            dict(ekf.measurement_noise),
        )
    with pytest.raises(ValueError, match="measurement_noise\\['camera'\\] has dimension 2"):
        ExtendedKalmanFilter(
            DifferentialDrive(),
            DiagonalCovariance([1.0, 1.0, 1.0]),
            dict(ekf.sensors),
            {"camera": DiagonalCovariance([1.0, 1.0])},
        )
