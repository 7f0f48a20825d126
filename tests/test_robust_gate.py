"""The robust alternative to the χ² gate: Huber down-weighting (``gate_mode: huber``).

Checked against a dense update written from the equations (S̃ = H P Hᵀ + blockdiag(R / w_i),
w_i = min(1, √γ / d_i)), in both update forms, values and gradients; against the
scalar limit of bounded influence; and SLAM's structured update against the EKF's.
"""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from helpers import CONFIG_DIR
from test_slam import data_for, filters, run

from torchekf.filter import ExtendedKalmanFilter, update
from torchekf.manifolds import VectorSpace
from torchekf.models import FunctionObservationModel
from torchekf.slam import EKFSLAM
from torchekf.spec import ConfigError, build_filter, filter_spec

GAMMA = 9.0  # √γ = 3


def linear_sensor(num_blocks=5, n=4, m=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    h = torch.randn(num_blocks, m, n, generator=gen)
    return h, FunctionObservationModel(lambda x: h @ x, VectorSpace(n), VectorSpace(m), num_blocks)


def dense_huber_update(mean, cov, h, noise, z, mask):
    """One sample: weights from each block's own S_i, then the joint update with R / w_i."""
    d2, blocks, weights = [], [], []
    for i in range(h.shape[0]):
        if not mask[i]:
            continue
        y = z[i] - h[i] @ mean
        s = h[i] @ cov @ h[i].T + noise
        d2 = float(y @ torch.linalg.solve(s.detach(), y.detach()))
        w = min(1.0, math.sqrt(GAMMA / d2))
        blocks.append(i)
        weights.append(w)
    hh = torch.cat([h[i] for i in blocks])
    y = torch.cat([z[i] - h[i] @ mean for i in blocks])
    big_r = torch.block_diag(*[noise / w for w in weights])
    s = hh @ cov @ hh.T + big_r
    gain = cov @ hh.T @ torch.linalg.inv(s)
    new_mean = mean + gain @ y
    new_cov = cov - gain @ s @ gain.T
    ll = -0.5 * (y @ torch.linalg.solve(s, y) + torch.logdet(s) + len(y) * math.log(2 * math.pi))
    return new_mean, new_cov, ll, weights


@pytest.mark.parametrize("form", ["information", "covariance"])
def test_huber_update_is_the_dense_update_with_noise_inflated_by_one_over_w(form):
    h, sensor = linear_sensor()
    batch, k, m = 3, h.shape[0], h.shape[1]
    gen = torch.Generator().manual_seed(1)
    mean = torch.randn(batch, 4, generator=gen)
    a = torch.randn(batch, 4, 4, generator=gen)
    cov = a @ a.mT + 0.5 * torch.eye(4)
    log_std = torch.tensor([-0.3, 0.2], requires_grad=True)
    z = (h @ mean[:, None, :, None])[..., 0] + 0.3 * torch.randn(batch, k, m, generator=gen)
    z[0, 1] += 40.0  # far beyond the gate
    z[1, 3] -= 15.0
    z[2, 0] += 8.0
    mask = torch.ones(batch, k, dtype=torch.bool)
    mask[1, 0] = False
    chol = torch.diag(log_std.exp())
    res = update(
        mean, cov, sensor, chol, z, mask, form=form, gate_threshold=GAMMA, gate_mode="huber"
    )
    grad = torch.autograd.grad(res.log_likelihood.sum(), log_std)[0]
    ref_grad = torch.zeros(2)
    down = 0
    for b in range(batch):
        noise = torch.diag((2.0 * log_std).exp())  # its own graph per sample
        new_mean, new_cov, ll, weights = dense_huber_update(
            mean[b], cov[b], h, noise, z[b], mask[b]
        )
        torch.testing.assert_close(res.mean[b], new_mean.detach(), rtol=0, atol=1e-10)
        torch.testing.assert_close(res.cov[b], new_cov.detach(), rtol=0, atol=1e-10)
        torch.testing.assert_close(res.log_likelihood[b], ll.detach(), rtol=0, atol=1e-10)
        ref_grad += torch.autograd.grad(ll, log_std)[0]
        down += sum(w < 1.0 for w in weights)
        # Down-weighted blocks are reported in gated and still used.
        assert res.gated[b].sum() == sum(w < 1.0 for w in weights)
    assert down >= 3
    torch.testing.assert_close(grad, ref_grad, rtol=0, atol=1e-10)
    assert torch.equal(res.used, mask)
    assert res.count.tolist() == (mask.sum(-1) * m).tolist()


def test_huber_influence_is_bounded_by_its_scalar_limit():
    """Scalar x, P = p, R = r: with d = |y| / √S beyond k = √γ, R̃ = r d / k and the
    shift p y / (p + r d / k) tends to k p √S / r as y → ∞; the rejecting gate does
    not move, the plain update moves by p y / S."""
    p, r = 2.0, 0.5
    sensor = FunctionObservationModel(lambda x: x[None], VectorSpace(1), VectorSpace(1))
    limit = math.sqrt(GAMMA) * p * math.sqrt(p + r) / r
    mean, cov, chol = torch.zeros(1, 1), torch.full((1, 1, 1), p), torch.full((1, 1), r**0.5)
    for y in (1e3, 1e6):
        z = torch.full((1, 1, 1), y)
        huber = update(mean, cov, sensor, chol, z, gate_threshold=GAMMA, gate_mode="huber")
        reject = update(mean, cov, sensor, chol, z, gate_threshold=GAMMA)
        plain = update(mean, cov, sensor, chol, z)
        d = y / math.sqrt(p + r)
        expected = p * y / (p + r * d / math.sqrt(GAMMA))
        assert huber.mean.item() == pytest.approx(expected, rel=1e-12)
        # shift = limit / (1 + p k √S / (r y)): below the limit, by at most that fraction.
        gap = p * math.sqrt(GAMMA) * math.sqrt(p + r) / (r * y)
        assert huber.mean.item() <= limit
        assert huber.mean.item() == pytest.approx(limit, rel=1.001 * gap)
        assert reject.mean.item() == 0.0
        assert plain.mean.item() == pytest.approx(p * y / (p + r), rel=1e-12)
    # Within the gate the Huber update is the plain one.
    z = torch.full((1, 1, 1), 1.0)
    inside = update(mean, cov, sensor, chol, z, gate_threshold=GAMMA, gate_mode="huber")
    assert inside.mean.item() == pytest.approx(p / (p + r), rel=1e-14)
    assert not inside.gated.any()


def known_map_and_slam_with_outliers(options: dict, jump_scale: float):
    """The camera filters of tests/test_slam.py with gate ``options`` ({gates, gate_modes,
    gate_statistics}), 5 % of the blocks moved by ``jump_scale`` σ_R; SLAM starts with
    every slot known exactly. Returns (SLAM result, known-map EKF result, data, hits,
    the known-map filter's parts)."""
    known, slam, truth = filters("camera", 12)
    data = data_for(known, batch=4, steps=40)
    gen = torch.Generator().manual_seed(3)
    hits = data["mask_s"] & (torch.rand(data["mask_s"].shape, generator=gen) < 0.05)
    chol = known.measurement_noise["s"].cholesky().detach()
    jump = jump_scale * torch.nn.functional.normalize(
        torch.randn(*data["meas_s"].shape, generator=gen), dim=-1
    )
    data["meas_s"] = torch.where(hits[..., None], data["meas_s"] + jump @ chol.mT, data["meas_s"])
    parts = (known.motion, known.process_noise, dict(known.sensors), dict(known.measurement_noise))
    known_g = ExtendedKalmanFilter(*parts, **options)
    slam_g = EKFSLAM(
        known.motion,
        known.process_noise,
        dict(slam.sensors),
        dict(slam.measurement_noise),
        **options,
    )
    batch = data["controls"].shape[0]
    slam_out = run(
        slam_g,
        data,
        initial_landmarks=truth.expand(batch, -1, -1),
        initial_active=torch.ones(batch, 12, dtype=torch.bool),
    )
    return slam_out, run(known_g, data), data, hits, parts


def test_slam_huber_equals_the_known_map_filter_huber():
    """With every slot known exactly, EKF-SLAM's structured Huber update is the EKF's."""
    robust = dict(gates={"s": 0.999}, gate_modes={"s": "huber"})
    slam_out, reference, data, _, parts = known_map_and_slam_with_outliers(robust, 30.0)
    assert reference.gated["s"].sum() >= 10
    assert torch.equal(slam_out.gated["s"], reference.gated["s"])
    for name in ("mean", "cov", "log_likelihood", "nis"):
        torch.testing.assert_close(
            getattr(slam_out, name), getattr(reference, name), rtol=0, atol=1e-9
        )
    # Down-weighting is not rejecting: the rejecting gate gives another result.
    other = run(ExtendedKalmanFilter(*parts, gates={"s": 0.999}), data)
    assert (other.mean - reference.mean).abs().max() > 1e-3


def test_gate_mode_round_trips_through_specs_and_bad_values_are_named():
    spec = yaml.safe_load((CONFIG_DIR / "diffdrive_camera.yaml").read_text())["model"]["filter"]
    spec["sensors"]["camera"]["gate"] = 0.999
    spec["sensors"]["camera"]["gate_mode"] = "huber"
    built = build_filter(spec, base_dir=CONFIG_DIR)
    assert built.gate_modes == {"camera": "huber"}
    written = filter_spec(built)
    assert written["sensors"]["camera"]["gate_mode"] == "huber"
    assert build_filter(written, base_dir=CONFIG_DIR).gate_modes == {"camera": "huber"}
    spec["sensors"]["camera"]["gate_mode"] = "soft"
    with pytest.raises(ConfigError, match=r"filter.sensors.camera.gate_mode must be one of"):
        build_filter(spec, base_dir=CONFIG_DIR)
    del spec["sensors"]["camera"]["gate"]
    spec["sensors"]["camera"]["gate_mode"] = "huber"
    with pytest.raises(ConfigError, match=r"gate_mode is given without filter.sensors.camera.gate"):
        build_filter(spec, base_dir=CONFIG_DIR)
    parts = (built.motion, built.process_noise, dict(built.sensors), dict(built.measurement_noise))
    with pytest.raises(ValueError, match=r"gate_modes names 'camera', which has no gate"):
        ExtendedKalmanFilter(*parts, gate_modes={"camera": "huber"})
    with pytest.raises(ValueError, match=r"gate_mode must be one of \('reject', 'huber'\)"):
        update(
            torch.zeros(1, 1),
            torch.eye(1)[None],
            FunctionObservationModel(lambda x: x[None], VectorSpace(1), VectorSpace(1)),
            torch.eye(1),
            torch.zeros(1, 1, 1),
            gate_threshold=1.0,
            gate_mode="Huber",
        )
