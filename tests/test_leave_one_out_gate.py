"""The leave-one-out gate statistic (``gate_statistic: leave_one_out``): each block judged
against the update by the step's other blocks, from one joint update (post-fit residual
r_i = y_i − H_i δ, C_i = R − H_i P⁺ H_iᵀ, d_i² = r_iᵀ C_i⁻¹ r_i).

Checked against brute force (re-running the update without block i), on the camera
scenario where the predicted statistic misses outliers hidden in a large S, and in
EKF-SLAM against the known-map EKF.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from helpers import CONFIG_DIR
from test_robust_gate import known_map_and_slam_with_outliers, linear_sensor

from torchekf.chi2 import chi2_quantile
from torchekf.filter import ExtendedKalmanFilter, _information_form, _leave_one_out_distance, update
from torchekf.io import run_on_data
from torchekf.sim import simulate_from_spec
from torchekf.spec import ConfigError, build_filter, filter_spec


def test_leave_one_out_distance_is_the_distance_from_the_update_without_the_block():
    h, sensor = linear_sensor(num_blocks=6)
    batch, k, m = 2, h.shape[0], h.shape[1]
    gen = torch.Generator().manual_seed(4)
    mean = torch.randn(batch, 4, generator=gen)
    a = torch.randn(batch, 4, 4, generator=gen)
    cov = a @ a.mT + 0.5 * torch.eye(4)
    chol = torch.diag(torch.tensor([0.4, 0.7]))
    z = (h @ mean[:, None, :, None])[..., 0] + 0.5 * torch.randn(batch, k, m, generator=gen)
    z[0, 2] += 5.0
    used = torch.ones(batch, k, dtype=torch.bool)
    used[1, 4] = False
    pred, jac, _ = sensor.predict(mean)
    loo = _leave_one_out_distance(
        _information_form, cov, jac, pred, z, used, sensor, chol, torch.zeros(batch, k)
    )
    for b in range(batch):
        for i in range(k):
            if not used[b, i]:
                assert loo[b, i] == 0.0
                continue
            others = used[b : b + 1].clone()
            others[0, i] = False
            res = update(mean[b : b + 1], cov[b : b + 1], sensor, chol, z[b : b + 1], others)
            e = z[b, i] - h[i] @ res.mean[0]
            s = h[i] @ res.cov[0] @ h[i].T + chol @ chol.T
            expected = e @ torch.linalg.solve(s, e)
            torch.testing.assert_close(loo[b, i], expected, rtol=1e-10, atol=1e-12)


def camera_with_outliers(statistic: str, batch: int = 32):
    cfg = yaml.safe_load((CONFIG_DIR / "diffdrive_camera.yaml").read_text())
    sim = cfg["data"]["simulation"]
    sim["num_sequences"] = batch
    sim["outliers"] = {"camera": {"fraction": 0.01, "scale": 10.0}}
    sim["filter"]["sensors"]["camera"]["gate"] = 0.999
    sim["filter"]["sensors"]["camera"]["gate_statistic"] = statistic
    return simulate_from_spec(sim, base_dir=Path(CONFIG_DIR))


def test_leave_one_out_gate_finds_the_camera_outliers_the_predicted_one_misses():
    """10 σ_R jumps on the default camera: along u they hide in S (√S_uu ≈ 4 σ_u), so the
    predicted statistic rejects < 99 %; against the other landmarks of the step they
    stand out: ≥ 99 % rejected, ≤ 1 % of the clean blocks."""
    shares = {}
    for statistic in ("predicted", "leave_one_out"):
        data, ekf = camera_with_outliers(statistic)
        assert ekf.gate_statistics == {"camera": statistic}
        with torch.no_grad():
            result = run_on_data(ekf, data, return_innovations=False)
        hit, gated = data["outlier_camera"], result.gated["camera"]
        clean = data["mask_camera"] & ~hit
        assert hit.sum() >= 150
        shares[statistic] = ((gated & hit).sum() / hit.sum(), (gated & clean).sum() / clean.sum())
    assert shares["predicted"][0] < 0.99
    assert shares["leave_one_out"][0] >= 0.99
    assert shares["leave_one_out"][1] <= 0.01


def test_slam_leave_one_out_equals_the_known_map_filter():
    options = dict(gates={"s": 0.999}, gate_statistics={"s": "leave_one_out"})
    slam_out, reference, _, hits, _ = known_map_and_slam_with_outliers(options, 10.0)
    assert (reference.gated["s"] & hits).sum() >= 5
    assert torch.equal(slam_out.gated["s"], reference.gated["s"])
    for name in ("mean", "cov", "log_likelihood"):
        torch.testing.assert_close(
            getattr(slam_out, name), getattr(reference, name), rtol=0, atol=1e-9
        )


def test_gate_statistic_round_trips_and_bad_values_are_named():
    spec = yaml.safe_load((CONFIG_DIR / "diffdrive_camera.yaml").read_text())["model"]["filter"]
    spec["sensors"]["camera"].update(gate=0.999, gate_statistic="leave_one_out")
    built = build_filter(spec, base_dir=CONFIG_DIR)
    written = filter_spec(built)
    assert written["sensors"]["camera"]["gate_statistic"] == "leave_one_out"
    assert build_filter(written, base_dir=CONFIG_DIR).gate_statistics == {"camera": "leave_one_out"}
    assert built.gate_thresholds["camera"] == pytest.approx(float(chi2_quantile(0.999, 3)))
    spec["sensors"]["camera"]["gate_statistic"] = "posterior"
    with pytest.raises(ConfigError, match=r"filter.sensors.camera.gate_statistic must be one of"):
        build_filter(spec, base_dir=CONFIG_DIR)
    parts = (built.motion, built.process_noise, dict(built.sensors), dict(built.measurement_noise))
    with pytest.raises(ValueError, match=r"gate_statistics\['camera'\] must be one of"):
        ExtendedKalmanFilter(*parts, gates={"camera": 0.99}, gate_statistics={"camera": "x"})
