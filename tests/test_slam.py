"""EKF-SLAM against an independently written dense EKF-SLAM, the known-map limit,
gradients, the checkpointed unroll, and the corner cases of landmark activity.

The reference below is written from the equations, not from the library: per sequence,
the full state (x, y, θ, m_1 … m_N), autodiff Jacobians of h and of the mapping
function g, a dense H over the whole state, the Joseph-form update, and a landmark
initialised by augmenting the state when it is first seen.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import camera_extrinsic, ring_landmarks
from torch.func import jacfwd

from torchekf.filter import ExtendedKalmanFilter
from torchekf.models import (
    DifferentialDrive,
    PinholeDepthCamera,
    PositionSensor,
    RangeBearingSensor,
)
from torchekf.noise import DiagonalCovariance
from torchekf.sim import simulate
from torchekf.slam import EKFSLAM

INTRINSICS = {"fx": 520.0, "fy": 510.0, "cx": 318.0, "cy": 242.0}
Q_STD = [0.03, 0.02, 0.01]
DT = 0.1


def camera(landmarks, num=12):
    return PinholeDepthCamera(
        landmarks,
        dict(INTRINSICS),
        camera_extrinsic(),
        depth_range=(0.2, 12.0),
        num_landmarks=num,
    )


def beacons(landmarks, num=10):
    return RangeBearingSensor(
        landmarks, sensor_offset=(0.2, -0.1), max_range=5.0, num_landmarks=num
    )


def planar_landmarks(num=10, seed=3):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(num, 2, generator=gen) - 0.5) * 16.0


def filters(kind: str, num: int):
    """(the known-map filter that simulates, the SLAM filter that does not know the map)."""
    if kind == "camera":
        truth_map, make, r = ring_landmarks(num), camera, [2.0, 1.5, 0.05]
    else:
        truth_map, make, r = planar_landmarks(num), beacons, [0.05, 0.02]
    known = ExtendedKalmanFilter(
        DifferentialDrive(),
        DiagonalCovariance(Q_STD),
        {"s": make(truth_map, num)},
        {"s": DiagonalCovariance(r)},
    )
    slam = EKFSLAM(
        DifferentialDrive(),
        DiagonalCovariance(Q_STD),
        {"s": make(None, num)},
        {"s": DiagonalCovariance(r)},
    )
    return known, slam, truth_map


def data_for(known, batch=3, steps=30, seed=0):
    gen = torch.Generator().manual_seed(seed)
    controls = torch.stack(
        (0.5 + 0.2 * torch.rand(batch, steps, generator=gen), 0.6 * torch.ones(batch, steps)), -1
    )
    x0 = torch.zeros(batch, 3)
    x0[:, 2] = torch.rand(batch, generator=gen) * 6.0 - 3.0
    return simulate(known, controls, x0, torch.tensor([0.1, 0.1, 0.05]), DT, generator=gen)


def run(ekf, data, **kw):
    return ekf(
        data["controls"],
        {"s": data["meas_s"]},
        data["initial_mean"],
        data["initial_cov"],
        DT,
        {"s": data["mask_s"]},
        **kw,
    )


# --- the dense reference, from the equations ------------------------------------------


def wrap(a):
    return math.pi - torch.remainder(math.pi - a, 2 * math.pi)


def unicycle(x, u):
    """Exact differential-drive step (constant v, ω over the step)."""
    v, w = u[0], u[1]
    half = 0.5 * w * DT
    dist = DT * v * torch.sinc(half / math.pi)
    return torch.stack(
        (x[0] + dist * torch.cos(x[2] + half), x[1] + dist * torch.sin(x[2] + half), x[2] + DT * w)
    )


def camera_h(x, m, k, ext):
    c, s = torch.cos(x[2]), torch.sin(x[2])
    dx, dy = m[0] - x[0], m[1] - x[1]
    p_r = torch.stack((c * dx + s * dy, -s * dx + c * dy, m[2]))
    p_c = ext[:3, :3] @ p_r + ext[:3, 3]
    return torch.stack((k[0] * p_c[0] / p_c[2] + k[2], k[1] * p_c[1] / p_c[2] + k[3], p_c[2]))


def camera_g(x, z, k, ext):
    depth = z[2]
    p_c = torch.stack(((z[0] - k[2]) * depth / k[0], (z[1] - k[3]) * depth / k[1], depth))
    p_r = ext[:3, :3].T @ (p_c - ext[:3, 3])
    c, s = torch.cos(x[2]), torch.sin(x[2])
    return torch.stack((c * p_r[0] - s * p_r[1] + x[0], s * p_r[0] + c * p_r[1] + x[1], p_r[2]))


def beacon_h(x, m, offset):
    c, s = torch.cos(x[2]), torch.sin(x[2])
    px = x[0] + c * offset[0] - s * offset[1]
    py = x[1] + s * offset[0] + c * offset[1]
    dx, dy = m[0] - px, m[1] - py
    return torch.stack((torch.sqrt(dx * dx + dy * dy), wrap(torch.atan2(dy, dx) - x[2])))


def beacon_g(x, z, offset):
    c, s = torch.cos(x[2]), torch.sin(x[2])
    px = x[0] + c * offset[0] - s * offset[1]
    py = x[1] + s * offset[0] + c * offset[1]
    return torch.stack((px + z[0] * torch.cos(x[2] + z[1]), py + z[0] * torch.sin(x[2] + z[1])))


def dense_slam(kind, sensor, noise, data, b, num, w):
    """One sequence through the dense EKF-SLAM. Returns robot means (T, 3), robot
    covariances (T, 3, 3), landmarks (N, w) and their covariance at the end, and the
    per-step log-likelihood (T,)."""
    q = torch.diag(torch.tensor(Q_STD) ** 2)
    r = noise.matrix().detach()
    if kind == "camera":
        k = sensor.intrinsics.values().detach()
        ext = sensor.extrinsic.detach()

        def h(x, m):
            return camera_h(x, m, k, ext)

        def g(x, z):
            return camera_g(x, z, k, ext)

        angles = []
    else:
        offset = sensor.mount.translation.detach()[:2]

        def h(x, m):
            return beacon_h(x, m, offset)

        def g(x, z):
            return beacon_g(x, z, offset)

        angles = [1]
    d = 3 + num * w
    state = torch.zeros(d)
    state[:3] = data["initial_mean"][b]
    cov = torch.zeros(d, d)
    cov[:3, :3] = data["initial_cov"][b]
    active = [False] * num
    means, covs, lls = [], [], []
    for t in range(data["controls"].shape[1]):
        u = data["controls"][b, t]
        f_r = jacfwd(unicycle)(state[:3], u)
        big_f = torch.eye(d)
        big_f[:3, :3] = f_r
        state = state.clone()
        state[:3] = unicycle(state[:3], u)
        state[2] = wrap(state[2])
        big_q = torch.zeros(d, d)
        big_q[:3, :3] = q
        cov = big_f @ cov @ big_f.T + big_q
        z_all, mask = data["meas_s"][b, t], data["mask_s"][b, t]
        seen = [i for i in range(num) if bool(mask[i]) and active[i]]
        if kind == "camera":  # the library's valid(): in front of the camera at the estimate
            seen = [i for i in seen if h(state[:3], state[3 + 3 * i : 6 + 3 * i])[2] > 0.2]
        ll = torch.zeros(())
        if seen:

            def stacked(s, seen=seen):
                return torch.cat([h(s[:3], s[3 + w * i : 3 + w * (i + 1)]) for i in seen])

            pred = stacked(state)
            big_h = jacfwd(stacked)(state)
            y = torch.cat([z_all[i] for i in seen]) - pred
            for j in range(len(seen)):
                for a in angles:
                    y[j * len(z_all[0]) + a] = wrap(y[j * len(z_all[0]) + a])
            big_r = torch.block_diag(*[r] * len(seen))
            s_mat = big_h @ cov @ big_h.T + big_r
            gain = torch.linalg.solve(s_mat, big_h @ cov).T
            state = state + gain @ y
            state[2] = wrap(state[2])
            a = torch.eye(d) - gain @ big_h
            cov = a @ cov @ a.T + gain @ big_r @ gain.T
            ll = torch.distributions.MultivariateNormal(torch.zeros_like(y), s_mat).log_prob(y)
        for i in range(num):
            if bool(mask[i]) and not active[i]:
                z = z_all[i]
                m = g(state[:3], z)
                g_x = jacfwd(g, argnums=0)(state[:3], z)
                g_z = jacfwd(g, argnums=1)(state[:3], z)
                rows = slice(3 + w * i, 3 + w * (i + 1))
                state = state.clone()
                state[rows] = m
                cross = g_x @ cov[:3, :]
                cov = cov.clone()
                cov[rows, :] = cross
                cov[:, rows] = cross.T
                cov[rows, rows] = g_x @ cov[:3, :3] @ g_x.T + g_z @ r @ g_z.T
                active[i] = True
        means.append(state[:3].clone())
        covs.append(cov[:3, :3].clone())
        lls.append(ll)
    return torch.stack(means), torch.stack(covs), state[3:].reshape(num, w), cov, torch.stack(lls)


@pytest.mark.parametrize(
    "kind, width, num, batch", [("camera", 3, 12, 3), ("beacons", 2, 10, 3), ("camera", 3, 40, 5)]
)
def test_structured_slam_equals_the_dense_reference(kind, width, num, batch):
    """With 40 landmarks many are first seen together, in numbers that differ across the
    batch, so initialisations pad with already active slots."""
    known, slam, _ = filters(kind, num)
    data = data_for(known, batch=batch)
    result = run(slam, data)
    first = result.landmark_active.to(torch.int8).argmax(1)
    ever = result.landmark_active.any(1)
    # Landmarks are first seen at different steps in different sequences.
    assert (
        len({tuple(f.tolist()) for f in torch.where(ever, first, -1)}) == data["controls"].shape[0]
    )
    assert (first[ever] > 0).any() and ever.sum() > 6
    for b in range(data["controls"].shape[0]):
        mean, cov, lms, joint, ll = dense_slam(
            kind, slam.sensors["s"], slam.measurement_noise["s"], data, b, num, width
        )
        torch.testing.assert_close(result.mean[b], mean, rtol=0, atol=1e-9)
        torch.testing.assert_close(result.cov[b], cov, rtol=0, atol=1e-9)
        torch.testing.assert_close(result.log_likelihood[b], ll, rtol=0, atol=1e-9)
        act = result.landmark_active[b, -1]
        torch.testing.assert_close(result.landmarks[b, -1][act], lms[act], rtol=0, atol=1e-9)
        torch.testing.assert_close(result.final_cov[b], joint, rtol=0, atol=1e-9)
    assert torch.equal(result.final_cov, result.final_cov.mT)


def test_all_slots_known_exactly_is_the_known_map_filter():
    known, slam, truth = filters("camera", 12)
    data = data_for(known, steps=40)
    batch = data["controls"].shape[0]
    slam_known = run(
        slam,
        data,
        initial_landmarks=truth.expand(batch, -1, -1),
        initial_active=torch.ones(batch, 12, dtype=torch.bool),
    )
    reference = run(known, data)
    torch.testing.assert_close(slam_known.mean, reference.mean, rtol=0, atol=1e-9)
    torch.testing.assert_close(slam_known.cov, reference.cov, rtol=0, atol=1e-9)
    torch.testing.assert_close(
        slam_known.log_likelihood, reference.log_likelihood, rtol=0, atol=1e-9
    )


def test_checkpointed_gradients_equal_the_plain_ones():
    known, slam, _ = filters("camera", 12)
    data = data_for(known, steps=25)
    grads = []
    for every in (None, 7):
        slam.checkpoint_every = every
        slam.zero_grad()
        run(slam, data).log_likelihood.sum().backward()
        grads.append({n: p.grad.clone() for n, p in slam.named_parameters()})
    assert set(grads[0]) == {
        "process_noise.log_std",
        "sensors.s.intrinsics.focal_scale",
        "sensors.s.intrinsics.center_offset",
        "measurement_noise.s.log_std",
    }
    for name, grad in grads[0].items():
        assert grad.abs().sum() > 0
        torch.testing.assert_close(grads[1][name], grad, rtol=1e-10, atol=1e-10)


def test_gradcheck_through_initialisation_and_update():
    known, slam, _ = filters("camera", 12)
    data = data_for(known, batch=2, steps=8)
    params = dict(slam.named_parameters())
    names = list(params)

    def loss(*values):
        state = dict(zip(names, values))
        out = torch.func.functional_call(
            slam,
            state,
            (
                data["controls"],
                {"s": data["meas_s"]},
                data["initial_mean"],
                data["initial_cov"],
                DT,
                {"s": data["mask_s"]},
            ),
        )
        return out.log_likelihood.sum()

    values = tuple(p.detach().clone().requires_grad_() for p in params.values())
    assert torch.autograd.gradcheck(loss, values, eps=1e-6, atol=1e-5)


def test_activity_corner_cases_and_inactive_slots_change_nothing():
    known, slam, truth = filters("camera", 12)
    data = data_for(known, batch=4, steps=20)
    mask = data["mask_s"].clone()
    mask[0] = False  # sequence 0 sees no landmark at all
    mask[1, :, :] = False
    mask[1, 0, :] = known.sensors["s"].visible(data["states"][1, 0])  # all seen at step 0
    meas = data["meas_s"].clone()
    with torch.no_grad():
        clean = known.sensors["s"](data["states"][2])  # (T, K, 3), noise-free
    mask[2, :, 3] = False
    mask[2, 5, 3] = True  # landmark 3 seen once, mid-run
    mask[2, :, 4] = False
    mask[2, -1, 4] = True  # landmark 4 seen only at the last step
    meas[2, 5, 3], meas[2, -1, 4] = clean[5, 3], clean[-1, 4]
    data["mask_s"], data["meas_s"] = mask, meas
    result = run(slam, data)
    assert not result.landmark_active[0].any()
    assert torch.equal(result.landmark_active[1, 0], mask[1, 0])
    assert not result.landmark_active[2, :5, 3].any() and result.landmark_active[2, 5:, 3].all()
    assert not result.landmark_active[2, :-1, 4].any() and result.landmark_active[2, -1, 4]
    # A sequence without landmarks is the robot's dead reckoning: no update, no likelihood.
    assert (result.log_likelihood[0] == 0).all() and (result.count[0] == 0).all()
    for out in (result.mean, result.cov, result.landmarks, result.landmark_cov):
        assert torch.isfinite(out).all()
    inactive = ~result.landmark_active[:, -1]
    assert (result.landmarks[:, -1][inactive] == 0).all()
    assert (result.landmark_cov[:, -1][inactive] == 0).all()
    # Extra never-seen slots change no value and no gradient.
    wide = EKFSLAM(
        DifferentialDrive(),
        DiagonalCovariance(Q_STD),
        {"s": camera(None, 15)},
        {"s": DiagonalCovariance([2.0, 1.5, 0.05])},
    )
    pad = {k: v for k, v in data.items()}
    pad["meas_s"] = torch.cat((data["meas_s"], torch.full((4, 20, 3, 3), math.nan)), 2)
    pad["mask_s"] = torch.cat((mask, torch.zeros(4, 20, 3, dtype=torch.bool)), 2)
    grads = []
    for model, d in ((slam, data), (wide, pad)):
        model.zero_grad()
        out = run(model, d)
        out.log_likelihood.sum().backward()
        grads.append((out, {n: p.grad.clone() for n, p in model.named_parameters()}))
    (a, ga), (b, gb) = grads
    torch.testing.assert_close(b.mean, a.mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(b.log_likelihood, a.log_likelihood, rtol=0, atol=1e-12)
    torch.testing.assert_close(b.landmarks[:, :, :12], a.landmarks, rtol=0, atol=1e-12)
    for name in ga:
        torch.testing.assert_close(gb[name], ga[name], rtol=1e-12, atol=1e-12)


def test_robot_sensors_update_the_map_through_the_cross_covariance():
    """A GPS beside the mapping camera: the robot-only update is the structured one with
    H_m = 0, and it moves the landmarks through P_mr (a dense check of one step)."""
    known, slam, _ = filters("camera", 12)
    data = data_for(known, batch=2, steps=12)
    gps = PositionSensor(state_space=slam.motion.state_space)
    both = EKFSLAM(
        DifferentialDrive(),
        DiagonalCovariance(Q_STD),
        {"s": camera(None), "gps": gps},
        {"s": DiagonalCovariance([2.0, 1.5, 0.05]), "gps": DiagonalCovariance([0.3, 0.3, 0.1])},
    )
    fixes = data["states"][..., None, :2]
    fixes = torch.cat((fixes, torch.zeros_like(fixes[..., :1])), -1)
    args = (
        data["controls"],
        {"s": data["meas_s"], "gps": fixes},
        data["initial_mean"],
        data["initial_cov"],
        DT,
        {"s": data["mask_s"]},
    )
    with_gps = both(*args)
    without = run(slam, data)
    moved = (with_gps.landmarks - without.landmarks).abs().amax((-1, -2))
    assert (moved[:, -1] > 1e-6).all()
    assert torch.isfinite(with_gps.final_cov).all()
    eig = torch.linalg.eigvalsh(with_gps.final_cov)
    assert (eig > -1e-10).all()


def test_initialisations_padded_with_active_slots_match_the_dense_reference():
    """At one step sequence 0 initialises two landmarks and sequence 1 one, while both
    already have active ones: the second entry of sequence 1 pads with an active slot."""
    known, slam, _ = filters("camera", 12)
    data = data_for(known, batch=2, steps=16)
    mask, meas = data["mask_s"].clone(), data["meas_s"].clone()
    with torch.no_grad():
        clean = known.sensors["s"](data["states"])  # (B, T, K, 3)
    t0 = 9
    seen = mask.any(1)
    for b, count in ((0, 2), (1, 1)):
        earlier = [k for k in range(12) if mask[b, :t0, k].any()]
        assert earlier, "the sequence needs active landmarks before t0"
        fresh = [k for k in range(12) if k not in earlier][:count]
        for k in fresh:
            mask[b, :, k] = False
            mask[b, t0:, k] = True
            meas[b, t0:, k] = clean[b, t0:, k]
        for k in range(12):  # no other landmark is first seen at t0
            if k not in fresh and mask[b, t0, k] and not mask[b, :t0, k].any():
                mask[b, t0, k] = False
    assert seen.any()
    data["mask_s"], data["meas_s"] = mask, meas
    result = run(slam, data)
    new_at_t0 = (result.landmark_active[:, t0] & ~result.landmark_active[:, t0 - 1]).sum(1)
    assert new_at_t0.tolist() == [2, 1]
    for b in range(2):
        mean, cov, lms, joint, ll = dense_slam(
            "camera", slam.sensors["s"], slam.measurement_noise["s"], data, b, 12, 3
        )
        torch.testing.assert_close(result.mean[b], mean, rtol=0, atol=1e-9)
        torch.testing.assert_close(result.final_cov[b], joint, rtol=0, atol=1e-9)
        torch.testing.assert_close(result.log_likelihood[b], ll, rtol=0, atol=1e-9)
