"""The χ² outlier gate: it rejects injected 10σ outliers and keeps clean blocks, it is
exactly a mask (values and gradients equal the ungated filter with those blocks masked),
it works in EKF-SLAM, it round-trips through specs, and learning with it recovers the
noise that outliers otherwise inflate."""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, camera_filter, quiet_fit

from torchekf.chi2 import chi2_quantile
from torchekf.filter import ExtendedKalmanFilter, predict
from torchekf.sim import simulate, smooth_controls
from torchekf.spec import build_filter, filter_spec

GATE = 0.999


def gated_camera(gate=GATE):
    ekf = camera_filter(12)
    return ExtendedKalmanFilter(
        ekf.motion,
        ekf.process_noise,
        dict(ekf.sensors),
        dict(ekf.measurement_noise),
        gates=None if gate is None else {"camera": gate},
    )


def data_with_outliers(ekf, batch=48, steps=60, fraction=0.01, scale=10.0, seed=0):
    gen = torch.Generator().manual_seed(seed)
    controls = smooth_controls(batch, steps, 0.1, [0.8, 0.2], [0.3, 0.3], generator=gen)
    x0 = torch.zeros(batch, 3)
    x0[:, 2] = torch.rand(batch, generator=gen) * 6.0 - 3.0
    data = simulate(
        ekf,
        controls,
        x0,
        torch.tensor([0.1, 0.1, 0.05]),
        0.1,
        generator=gen,
        outliers={"camera": (fraction, scale)},
    )
    return data


def run(ekf, data, mask=None):
    return ekf(
        data["controls"],
        {"camera": data["meas_camera"]},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        {"camera": data["mask_camera"] if mask is None else mask},
    )


def test_the_gate_rejects_injected_outliers_and_keeps_clean_blocks():
    """1 % of the measured blocks jump by 10 standard deviations of their innovation
    (10 L_S u, u a random unit vector, with S the block's S = H P Hᵀ + R of the clean
    run): ≥ 99 % are rejected at the 0.999 gate, ≤ 1 % of the clean blocks are."""
    ekf = gated_camera()
    data = data_with_outliers(ekf, batch=128, steps=100, fraction=0.0)
    with torch.no_grad():
        clean = run(gated_camera(None), data)
    s_blocks = clean.innovation_covs["camera"]
    measured = clean.masks["camera"]
    gen = torch.Generator().manual_seed(1)
    outlier = measured & (torch.rand(measured.shape, generator=gen) < 0.01)
    u = torch.nn.functional.normalize(torch.randn(*s_blocks.shape[:-1], generator=gen), dim=-1)
    chol = torch.linalg.cholesky_ex(s_blocks + torch.eye(3) * ~measured[..., None, None])[0]
    jump = 10.0 * (chol @ u[..., None])[..., 0]
    data["meas_camera"] = torch.where(
        outlier[..., None], data["meas_camera"] + jump, data["meas_camera"]
    )
    assert outlier.sum() >= 50
    with torch.no_grad():
        result = run(ekf, data)
    gated = result.gated["camera"]
    rejected = (gated & outlier).sum() / outlier.sum()
    false_alarms = (gated & measured & ~outlier).sum() / (measured & ~outlier).sum()
    assert rejected >= 0.99
    assert false_alarms <= 0.01
    # Gated blocks are not used.
    assert not (result.masks["camera"] & gated).any()


def test_simulated_outliers_are_jumps_of_the_stated_size():
    ekf = gated_camera(None)
    data = data_with_outliers(ekf, batch=64, steps=40, fraction=0.05, scale=10.0)
    clean = data_with_outliers(ekf, batch=64, steps=40, fraction=0.0)
    hit = data["outlier_camera"]
    assert hit.any() and (hit <= data["mask_camera"]).all()
    for key in ("states", "mask_camera", "controls"):
        assert torch.equal(data[key], clean[key])  # the outliers draw from their own stream
    chol = ekf.measurement_noise["camera"].cholesky().detach()
    jump = torch.linalg.solve_triangular(
        chol, (data["meas_camera"] - clean["meas_camera"])[hit][..., None], upper=False
    )[..., 0]
    torch.testing.assert_close(jump.norm(dim=-1), torch.full((int(hit.sum()),), 10.0))
    same = data["mask_camera"] & ~hit
    assert torch.equal(data["meas_camera"][same], clean["meas_camera"][same])


def trimmed_terms(ekf, gamma, data, reference, gated):
    """−½ Σ (γ + log det S_i + m log 2π) over the gated blocks, S_i = H_i P⁻ H_iᵀ + R from
    the masked reference run's filtered belief, predicted again here (differentiable)."""
    sensor, r = ekf.sensors["camera"], ekf.measurement_noise["camera"].matrix()
    q = ekf.process_noise.matrix()
    total = torch.zeros(())
    for b, t in {(int(b), int(t)) for b, t, _ in gated.nonzero()}:
        if t == 0:
            mean, cov = data["initial_mean"][b : b + 1], data["initial_cov"][b : b + 1]
        else:
            mean, cov = reference.mean[b : b + 1, t - 1], reference.cov[b : b + 1, t - 1]
        mean, cov = predict(mean, cov, ekf.motion, q, data["controls"][b : b + 1, t], 0.1)
        _, jac = sensor.jacobian(mean)
        for k in gated[b, t].nonzero()[:, 0].tolist():
            s = jac[0, k] @ cov[0] @ jac[0, k].T + r
            total = total - 0.5 * (gamma + torch.logdet(s) + 3 * math.log(2 * math.pi))
    return total


def test_the_gate_masks_the_state_update_and_charges_the_trimmed_likelihood():
    """Mean and covariance are those of the ungated filter with the gated blocks masked
    (1e-12, values and state gradients); the log-likelihood adds each gated block's term
    at the gate, −½ (γ + log det S_i + m log 2π), in value and gradient (1e-10)."""
    ekf, plain = gated_camera(), gated_camera(None)
    data = data_with_outliers(ekf, batch=8, steps=30, fraction=0.05)
    result = run(ekf, data)
    gated = result.gated["camera"]
    keep = data["mask_camera"] & ~gated
    assert gated.sum() >= 5
    reference = run(plain, data, keep)
    for name in ("mean", "cov", "nis", "count"):
        torch.testing.assert_close(
            getattr(result, name), getattr(reference, name), rtol=0, atol=1e-12
        )
    trimmed = trimmed_terms(plain, ekf.gate_thresholds["camera"], data, reference, gated)
    torch.testing.assert_close(
        result.log_likelihood.sum(),
        reference.log_likelihood.sum() + trimmed,
        rtol=1e-12,
        atol=1e-10,
    )
    for loss in ("state", "likelihood"):
        grads = []
        for model, out, extra in ((ekf, result, 0.0), (plain, reference, trimmed)):
            model.zero_grad()
            if loss == "state":
                value = out.mean.sum() + out.cov.sum()
            else:
                value = out.log_likelihood.sum() + extra
            value.backward(retain_graph=True)
            grads.append({n: p.grad.clone() for n, p in model.named_parameters()})
        for name, grad in grads[0].items():
            torch.testing.assert_close(grad, grads[1][name], rtol=1e-10, atol=1e-10)


def test_the_gate_threshold_is_the_chi2_quantile_and_round_trips_through_specs():
    ekf = gated_camera()
    assert ekf.gate_thresholds["camera"] == pytest.approx(16.2662, abs=1e-4)  # χ²₃(0.999)
    assert ekf.gate_thresholds["camera"] == pytest.approx(float(chi2_quantile(GATE, 3)))
    spec = yaml.safe_load((CONFIG_DIR / "diffdrive_camera.yaml").read_text())["model"]["filter"]
    spec["sensors"]["camera"]["gate"] = GATE
    built = build_filter(spec, base_dir=CONFIG_DIR)
    assert built.gates == {"camera": GATE}
    again = build_filter(filter_spec(built), base_dir=CONFIG_DIR)
    assert again.gates == {"camera": GATE}
    with pytest.raises(ValueError, match=r"gates\['camera'\] must be a probability in \(0, 1\)"):
        gated_camera(1.5)


def test_slam_gate_rejects_outliers_and_is_a_mask():
    from test_slam import data_for, filters

    from torchekf.slam import EKFSLAM

    known, slam, _ = filters("camera", 12)
    gated = EKFSLAM(
        slam.motion,
        slam.process_noise,
        dict(slam.sensors),
        dict(slam.measurement_noise),
        gates={"s": GATE},
    )
    data = data_for(known, batch=10, steps=60)
    gen = torch.Generator().manual_seed(5)
    meas = data["meas_s"].clone()
    hits = data["mask_s"] & (torch.rand(data["mask_s"].shape, generator=gen) < 0.05)
    # The first sighting initialises a landmark (no innovation): only later blocks count.
    later = data["mask_s"].cumsum(1) > 1
    hits &= later
    chol = slam.measurement_noise["s"].cholesky().detach()
    direction = torch.nn.functional.normalize(torch.randn(*meas.shape, generator=gen), dim=-1)
    # 30 σ of R: a landmark's own uncertainty can hide a 10 σ jump in SLAM (S ≫ R).
    meas = torch.where(hits[..., None], meas + 30.0 * direction @ chol.mT, meas)
    data["meas_s"] = meas
    args = (data["controls"], {"s": meas}, data["initial_mean"], data["initial_cov"], 0.1)
    with torch.no_grad():
        result = gated(*args, {"s": data["mask_s"]})
        reference = slam(*args, {"s": data["mask_s"] & ~result.gated["s"]})
    assert hits.sum() >= 40
    assert (result.gated["s"] & hits).sum() / hits.sum() >= 0.99
    clean = result.masks["s"].sum() + (result.gated["s"] & ~hits).sum()
    assert (result.gated["s"] & ~hits).sum() / clean <= 0.01
    for name in ("mean", "cov", "landmarks"):
        torch.testing.assert_close(
            getattr(result, name), getattr(reference, name), rtol=0, atol=1e-12
        )
    # The gated blocks are charged −½ (γ + log det S_i + m log 2π): never a gain.
    assert (result.log_likelihood.sum(1) < reference.log_likelihood.sum(1)).all()


@pytest.mark.parametrize("gate", [None, GATE])
def test_learning_with_outliers_needs_the_gate(gate, tmp_path):
    """linear_cv with 2 % of the fixes replaced by 10σ outliers, from its wrong initial
    values: with the gate (acting once the gate-free fit has converged) the learned R σ
    is within 5 % of the truth; without it the outliers inflate it by far more."""
    config = yaml.safe_load((CONFIG_DIR / "linear_cv.yaml").read_text())
    config["data"]["simulation"].update(num_sequences=64, num_steps=100)
    config["data"]["simulation"]["outliers"] = {"position": {"fraction": 0.02, "scale": 10.0}}
    if gate is not None:
        config["model"]["filter"]["sensors"]["position"]["gate"] = gate
        config["model"]["gate_from_epoch"] = "converged"
        config["trainer"]["max_epochs"] = 20
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    cli = quiet_fit(path, tmp_path)
    learned, true = cli.model.summary["learned"], cli.model.summary["true"]
    errors = [learned[k] / true[k] - 1 for k in learned if k.startswith("R.")]
    if gate is None:
        assert max(abs(e) for e in errors) > 0.2
    else:
        assert max(abs(e) for e in errors) < 0.05
        # The gates started at an epoch that had moved no parameter (rows of the
        # history: 0 = initial, e + 1 = after epoch e), and the fit went on after it.
        start, history = cli.model._gates_from, cli.model.history
        assert start is not None and 1 <= start < len(history) - 1
        assert history[start] == history[start - 1] or all(
            abs(history[start][k] - history[start - 1][k]) <= 2e-6 * abs(history[start][k])
            for k in history[start]
        )
        assert history[-1] != history[start]
