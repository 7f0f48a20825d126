"""The EKF on manifold states against a dense per-sequence EKF written here from the
equations, on two scenarios built from the repository's configs:

* SE(3): the ``se3_odometry_stereo`` truth (SE(3) odometry T⁺ = T exp(ξ^), full 6 × 6 Q,
  a rectified stereo camera on 20 landmarks) plus a GPS with a lever arm every 2nd step
  and one landmark behind the camera that is measured anyway (``valid`` must drop it);
* a product state: the ``quadrotor_imu_gps`` truth, (p, R, v, ω, a, b_g, b_a) with
  quadrotor dynamics, an IMU every step and a GPS (here with a lever arm) every 5th.

The reference never calls the library's models, state spaces or filter. It holds
rotations and poses as matrices and moves them with ``torch.linalg.matrix_exp`` of the
hat matrix (x ⊕ δ = x exp(δ^), the library's right perturbation), writes every model
from its defining equations with the calibration read from the plain-data spec, takes the
Jacobians by ``torch.func.jacfwd`` per sample,

    F = ∂ vee(f(x)⁻¹ f(x ⊕ δ, u)) / ∂δ,     H = ∂ h(x ⊕ δ) / ∂δ,     at δ = 0

(log's derivative at the identity is vee, so F needs no log), stacks the used
measurements of a sensor into one vector and updates with S = H P Hᵀ + blockdiag(R), a
dense solve for the gain, x⁺ = x ⊕ K y and the Joseph form. Both update forms of the
library must match it to 1e-9.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, run_npz
from torch.func import jacfwd

from torchekf.sim import simulate_from_spec
from torchekf.spec import random_landmarks

# Means, log-likelihoods and NIS to 1e-9; covariances (entries ≈ 1e-3) relative to 1e-9.
# Measured: ≤ 5e-12 (SE(3) scenario) and ≤ 3e-13 (quadrotor), all three forms.
TOL = {
    "mean": {"rtol": 0.0, "atol": 1e-9},
    "cov": {"rtol": 1e-9, "atol": 1e-15},
    "log_likelihood": {"rtol": 0.0, "atol": 1e-9},
    "nis": {"rtol": 0.0, "atol": 1e-9},
}
E3 = (0.0, 0.0, 1.0)

# ---------------------------------------------------------------- rotations and poses


def hat(w: torch.Tensor) -> torch.Tensor:
    """w^ ``(3, 3)`` of w ``(3,)``: hat(w) @ x = w × x."""
    z = torch.zeros_like(w[0])
    return torch.stack(
        (
            torch.stack((z, -w[2], w[1])),
            torch.stack((w[2], z, -w[0])),
            torch.stack((-w[1], w[0], z)),
        )
    )


def rot_exp(w: torch.Tensor) -> torch.Tensor:
    """exp(w^) ``(3, 3)``."""
    return torch.linalg.matrix_exp(hat(w))


def pose_exp(xi: torch.Tensor) -> torch.Tensor:
    """exp of the twist ξ = (v, ω): the matrix exponential of [[ω^, v], [0, 0]], ``(4, 4)``."""
    top = torch.cat((hat(xi[3:]), xi[:3, None]), 1)
    return torch.linalg.matrix_exp(torch.cat((top, torch.zeros(1, 4)), 0))


def skew_vee(M: torch.Tensor) -> torch.Tensor:
    """vee of the antisymmetric part of a 3 × 3 matrix: log(M) to first order at M = I."""
    A = 0.5 * (M - M.mT)
    return torch.stack((A[2, 1], A[0, 2], A[1, 0]))


def pose_matrix(x: torch.Tensor) -> torch.Tensor:
    """A point of the 12-entry [R | p] row-major layout as a 4 × 4 transform."""
    return torch.cat((x.reshape(3, 4), torch.tensor([[0.0, 0.0, 0.0, 1.0]])), 0)


def pose_point(T: torch.Tensor) -> torch.Tensor:
    """A 4 × 4 transform as a point of the [R | p] row-major layout ``(12,)``."""
    return T[:3].reshape(12)


# ---------------------------------------------------------------- the reference EKF

Sensor = tuple[Callable, torch.Tensor, Callable]  # (h(x) -> (K, m), R (m, m), valid(x) -> (K,))


def dense_ekf(
    motion: Callable,
    sensors: dict[str, Sensor],
    retract: Callable,
    local: Callable,
    Q: torch.Tensor,
    x0: torch.Tensor,
    P0: torch.Tensor,
    controls: torch.Tensor,
    meas: dict[str, torch.Tensor],
    masks: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """EKF over one sequence, every sensor of a step in the order of ``sensors``.

    Args:
        motion: f(x, u) on points ``(n,)``.
        sensors: name → (h, R, valid); h(x) ``(K, m)``, valid(x) bool ``(K,)``.
        retract: x ⊕ δ. local: the tangent from x to y, exact to first order at y = x.
        Q: ``(d, d)``. x0: ``(n,)``. P0: ``(d, d)``. controls: ``(T, du)``.
        meas: name → ``(T, K, m)`` (NaN = missing). masks: name → ``(T, K)``.

    Returns:
        ``mean (T, n)``, ``cov (T, d, d)``, ``log_likelihood (T,)``, ``nis (T,)`` and per
        sensor ``used.<name> (T, K)``.
    """
    d = Q.shape[0]
    zero = torch.zeros(d)
    x, P = x0.clone(), P0.clone()
    out: dict[str, list] = {"mean": [], "cov": [], "log_likelihood": [], "nis": []}
    out.update({f"used.{name}": [] for name in sensors})
    for t in range(controls.shape[0]):
        u = controls[t]
        nxt = motion(x, u)
        F = jacfwd(lambda delta, x=x, u=u, nxt=nxt: local(nxt, motion(retract(x, delta), u)))(zero)
        x, P = nxt, F @ P @ F.T + Q
        ll, nis = torch.zeros(()), torch.zeros(())
        for name, (h, R, valid) in sensors.items():
            z = meas[name][t]
            used = masks[name][t] & torch.isfinite(z).all(-1) & valid(x)
            out[f"used.{name}"].append(used)
            if not used.any():
                continue
            k = used.nonzero()[:, 0]
            H = jacfwd(lambda delta, x=x, h=h: h(retract(x, delta)))(zero)[k].reshape(-1, d)
            y = (z[k] - h(x)[k]).reshape(-1)
            Rb = torch.block_diag(*[R] * len(k))
            S = H @ P @ H.T + Rb
            K = torch.linalg.solve(S, H @ P).T
            x = retract(x, K @ y)
            A = torch.eye(d) - K @ H
            P = A @ P @ A.T + K @ Rb @ K.T
            quad = y @ torch.linalg.solve(S, y)
            nis = nis + quad
            ll = ll - 0.5 * (quad + torch.logdet(S) + len(y) * math.log(2 * math.pi))
        for key, value in zip(("mean", "cov", "log_likelihood", "nis"), (x, P, ll, nis)):
            out[key].append(value)
    return {key: torch.stack(values) for key, values in out.items()}


def assert_matches_reference(ekf, data, reference: Callable) -> None:
    """Both update forms (and "auto") against ``reference(b)`` for every sequence b."""
    refs = [reference(b) for b in range(data["controls"].shape[0])]
    for form in ("information", "covariance", "auto"):
        with torch.no_grad():
            res = run_npz(ekf, data, update_form=form)
        for b, ref in enumerate(refs):
            for key, tol in TOL.items():
                torch.testing.assert_close(
                    getattr(res, key)[b],
                    ref[key],
                    msg=lambda m, k=f"{form} {key}": f"{k}: {m}",
                    **tol,
                )
            for name, used in res.masks.items():
                assert torch.equal(used[b], ref[f"used.{name}"]), (form, name)


def diag_from_std(std) -> torch.Tensor:
    return torch.diag(torch.tensor(std) ** 2)


# ---------------------------------------------------------------- SE(3)


def se3_scenario() -> dict:
    """The ``se3_odometry_stereo`` simulation (2 × 10 steps) with the landmarks written out,
    one more far behind the start (never visible) and a GPS with a lever arm every 2nd step."""
    cfg = yaml.safe_load((CONFIG_DIR / "se3_odometry_stereo.yaml").read_text())
    sim = copy.deepcopy(cfg["data"]["simulation"])
    sim.update(num_sequences=2, num_steps=10, seed=5, rates={"gps": 2})
    stereo = sim["filter"]["sensors"]["stereo"]["model"]
    rnd = stereo["landmarks"]["random"]
    landmarks = random_landmarks(rnd["num"], rnd["low"], rnd["high"], rnd["seed"]).tolist()
    stereo["landmarks"] = landmarks + [[0.0, 0.0, -20.0]]
    sim["filter"]["sensors"]["gps"] = {
        "model": {"class": "PositionSensor", "lever_arm": [0.1, -0.2, 0.3]},
        "noise": {"std": [0.05, 0.04, 0.06]},
    }
    return sim


def test_se3_stereo_and_gps_match_the_dense_reference():
    sim = se3_scenario()
    data, ekf = simulate_from_spec(sim)
    true = sim["filter"]
    stereo = true["sensors"]["stereo"]["model"]
    fx, fy, cx, cy = (float(stereo["intrinsics"][k]) for k in ("fx", "fy", "cx", "cy"))
    baseline, min_depth = float(stereo["baseline"]), float(stereo["depth_range"][0])
    landmarks = torch.tensor(stereo["landmarks"])
    lever = torch.tensor(true["sensors"]["gps"]["model"]["lever_arm"])
    # The landmark behind the camera is measured at step 3: finite, masked in, not valid.
    behind = landmarks.shape[0] - 1
    data["mask_stereo"][:, 3, behind] = True
    data["meas_stereo"][:, 3, behind] = torch.tensor([300.0, 200.0, 4.0])

    def motion(x, xi):
        return pose_point(pose_matrix(x) @ pose_exp(xi))

    def retract(x, delta):
        return pose_point(pose_matrix(x) @ pose_exp(delta))

    def local(x, y):
        Tx, Ty = pose_matrix(x), pose_matrix(y)
        R, p = Tx[:3, :3], Tx[:3, 3]
        M = R.T @ Ty[:3, :3]
        return torch.cat((R.T @ (Ty[:3, 3] - p), skew_vee(M)))

    def camera_points(x):
        T = pose_matrix(x)
        return (landmarks - T[:3, 3]) @ T[:3, :3]  # rows Rᵀ(m − p); identity extrinsic

    def stereo_h(x):
        X, Y, Z = camera_points(x).unbind(-1)
        return torch.stack((fx * X / Z + cx, fy * Y / Z + cy, fx * baseline / Z), -1)

    def gps_h(x):
        T = pose_matrix(x)
        return (T[:3, 3] + T[:3, :3] @ lever)[None]

    sensors = {
        "stereo": (
            stereo_h,
            diag_from_std(true["sensors"]["stereo"]["noise"]["std"]),
            lambda x: camera_points(x)[:, 2] > min_depth,
        ),
        "gps": (
            gps_h,
            diag_from_std(true["sensors"]["gps"]["noise"]["std"]),
            lambda x: torch.ones(1, dtype=torch.bool),
        ),
    }
    Q = torch.tensor(true["process_noise"]["matrix"])

    def reference(b):
        return dense_ekf(
            motion,
            sensors,
            retract,
            local,
            Q,
            data["initial_mean"][b],
            data["initial_cov"][b],
            data["controls"][b],
            {name: data[f"meas_{name}"][b] for name in sensors},
            {name: data[f"mask_{name}"][b] for name in sensors},
        )

    # The scenario exercises what it should: several stereo blocks (information form under
    # "auto"), a 3-scalar GPS (covariance form), GPS-free steps, a dropped invalid block.
    counts = data["mask_stereo"].sum(-1)
    assert (counts >= 3).all() and data["mask_gps"][:, 1].sum() == 0
    assert data["mask_gps"][:, ::2].all()
    with torch.no_grad():
        assert not run_npz(ekf, data).masks["stereo"][:, 3, behind].any()
    assert_matches_reference(ekf, data, reference)


# ---------------------------------------------------------------- product state


def test_quadrotor_imu_gps_product_state_matches_the_dense_reference():
    cfg = yaml.safe_load((CONFIG_DIR / "quadrotor_imu_gps.yaml").read_text())
    sim = copy.deepcopy(cfg["data"]["simulation"])
    sim.update(num_sequences=2, num_steps=12, seed=5)
    lever = [0.05, -0.03, 0.1]
    sim["filter"]["sensors"]["gps"]["model"]["lever_arm"] = lever
    data, ekf = simulate_from_spec(sim)
    true = sim["filter"]
    base = true["motion"]["base"]
    assert base["acceleration_state"] and set(true["motion"]["states"]) == {"b_g", "b_a"}
    mass, J, g = float(base["mass"]), torch.diag(torch.tensor(base["inertia"])), 9.81
    J_inv, e3, lever_t = torch.linalg.inv(J), torch.tensor(E3), torch.tensor(lever)
    dt = float(data["dt"])

    # Ambient layout p 0:3, R 3:12 (row-major), v 12:15, ω 15:18, a 18:21, b_g 21:24,
    # b_a 24:27; tangent δp, δφ, δv, δω, δa, δb_g, δb_a (21).
    def split(x):
        return x[:3], x[3:12].reshape(3, 3), x[12:15], x[15:18], x[18:21], x[21:24], x[24:]

    def retract(x, delta):
        p, R = split(x)[:2]
        return torch.cat((p + delta[:3], (R @ rot_exp(delta[3:6])).reshape(9), x[12:] + delta[6:]))

    def local(x, y):
        return torch.cat((y[:3] - x[:3], skew_vee(split(x)[1].T @ split(y)[1]), y[12:] - x[12:]))

    def motion(x, u):
        # Zero-order hold over the step: thrust ρ along the body z axis, torque τ.
        p, R, v, w, _, b_g, b_a = split(x)
        rho, torque = u[0], u[1:]
        acc = -g * e3 + rho / mass * (R @ e3)
        R_next = R @ rot_exp(dt * w)
        w_next = w + dt * J_inv @ (torque - torch.linalg.cross(w, J @ w))
        return torch.cat(
            (
                p + dt * v + 0.5 * dt**2 * acc,
                R_next.reshape(9),
                v + dt * acc,
                w_next,
                -g * e3 + rho / mass * (R_next @ e3),  # the end-of-step acceleration
                b_g,
                b_a,
            )
        )

    def imu_h(x):
        _, R, _, w, a, b_g, b_a = split(x)
        return torch.cat((w + b_g, R.T @ (a + g * e3) + b_a))[None]  # gyro, specific force

    def gps_h(x):
        p, R = split(x)[:2]
        return (p + R @ lever_t)[None]

    def always(x):
        return torch.ones(1, dtype=torch.bool)

    sensors = {
        "imu": (imu_h, diag_from_std(true["sensors"]["imu"]["noise"]["std"]), always),
        "gps": (gps_h, diag_from_std(true["sensors"]["gps"]["noise"]["std"]), always),
    }
    Q = diag_from_std(true["process_noise"]["std"])

    def reference(b):
        return dense_ekf(
            motion,
            sensors,
            retract,
            local,
            Q,
            data["initial_mean"][b],
            data["initial_cov"][b],
            data["controls"][b],
            {name: data[f"meas_{name}"][b] for name in sensors},
            {name: data[f"mask_{name}"][b] for name in sensors},
        )

    assert data["mask_imu"].all() and data["mask_gps"][:, ::5].all()
    assert not data["mask_gps"][:, 1:5].any()
    assert_matches_reference(ekf, data, reference)


@pytest.mark.parametrize("angle", [1e-3, 1.0, 3.0])
def test_reference_maps_agree_with_closed_forms(angle):
    """Checks of the reference itself: matrix_exp of the hat matrix is Rodrigues' formula,
    and skew_vee of R₀ᵀ R₀ exp(δ^) is δ to first order."""
    axis = torch.tensor([1.0, -2.0, 0.5]) / math.sqrt(5.25)
    K = hat(axis)
    rodrigues = torch.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    torch.testing.assert_close(rot_exp(angle * axis), rodrigues, rtol=0, atol=1e-14)
    R0 = rot_exp(torch.tensor([0.3, -1.0, 2.0]))
    jac = jacfwd(lambda d: skew_vee(R0.T @ R0 @ rot_exp(d)))(torch.zeros(3))
    torch.testing.assert_close(jac, torch.eye(3), rtol=0, atol=1e-14)
