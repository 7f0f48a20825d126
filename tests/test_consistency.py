"""χ² quantiles against table values, the per-sensor NIS run against the filter, and the
consistency check: passes with the true parameters, fails with wrong ones."""

from __future__ import annotations

import pytest
import torch
from helpers import camera_data, camera_extrinsic, ring_landmarks

from torchekf.cli import main
from torchekf.consistency import (
    _chi2_test,
    binomial_quantile,
    check_consistency,
    chi2_quantile,
    format_consistency,
    run_per_sensor,
)
from torchekf.filter import ExtendedKalmanFilter
from torchekf.frames import PLANAR_POSE
from torchekf.io import export_params, save_data
from torchekf.models import (
    DifferentialDrive,
    LinearObservation,
    PinholeDepthCamera,
    PinholeIntrinsics,
)
from torchekf.noise import DiagonalCovariance

# (p, k, χ²_p(k)) from the standard table (4 significant digits there; exact here to 1e-4).
TABLE = [
    (0.975, 1, 5.0239),
    (0.025, 1, 0.000982),
    (0.95, 2, 5.9915),
    (0.025, 10, 3.2470),
    (0.975, 10, 20.4832),
    (0.5, 3, 2.3660),
    (0.025, 100, 74.2219),
    (0.975, 100, 129.5612),
]


@pytest.mark.parametrize(("p", "k", "value"), TABLE)
def test_chi2_quantile_matches_the_table(p, k, value):
    assert chi2_quantile(p, k).item() == pytest.approx(value, rel=1e-4)


def test_chi2_quantile_large_dof_and_vector_input():
    k = torch.tensor([1e4, 1e5, 1e6])
    got = chi2_quantile(0.975, k)
    # Wilson–Hilferty is accurate to O(1/k) relative for large k.
    z = 1.959963984540054
    wh = k * (1 - 2 / (9 * k) + z * (2 / (9 * k)).sqrt()) ** 3
    torch.testing.assert_close(got, wh.double(), rtol=1e-5, atol=0)
    with pytest.raises(ValueError, match=r"p must be in \(0, 1\)"):
        chi2_quantile(1.0, 3)


def test_binomial_quantile_by_hand():
    # X ~ Binomial(2, 1/2): P(X ≤ 0) = 1/4, P(X ≤ 1) = 3/4, P(X ≤ 2) = 1.
    assert binomial_quantile(2, 0.5, 0.2) == 0
    assert binomial_quantile(2, 0.5, 0.7) == 1
    assert binomial_quantile(2, 0.5, 0.8) == 2
    # Binomial(200, 0.05): mean 10, P(X ≤ 15) = 0.9556, P(X ≤ 14) = 0.9219.
    assert binomial_quantile(200, 0.05, 0.95) == 15


def test_chi2_test_accepts_the_mean_and_rejects_double():
    dof = torch.full((4, 50), 3.0)
    ok = _chi2_test("NIS[a]", dof.clone(), dof, 0.95, overall=True)
    assert ok.ratio == 1.0 and ok.overall_pass and ok.steps_outside == 0 and ok.passed
    lo, hi = ok.interval
    assert lo < 1 < hi
    assert hi * 600 == pytest.approx(chi2_quantile(0.975, 600).item(), rel=1e-12)
    bad = _chi2_test("NIS[a]", 2 * dof, dof, 0.95, overall=True)
    assert not bad.overall_pass and bad.steps_outside == 50 and not bad.passed


def two_sensor_filter(q_scale: float = 1.0, r_scale: float = 1.0) -> ExtendedKalmanFilter:
    cam = PinholeDepthCamera(
        ring_landmarks(12),
        PinholeIntrinsics(520.0, 510.0, 318.0, 242.0),
        camera_extrinsic(),
        depth_range=(0.2, 12.0),
    )
    gps = LinearObservation([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], state_space=PLANAR_POSE)
    return ExtendedKalmanFilter(
        DifferentialDrive(),
        DiagonalCovariance([0.03 * q_scale, 0.02 * q_scale, 0.01 * q_scale]),
        {"camera": cam, "gps": gps},
        {
            "camera": DiagonalCovariance([2.0 * r_scale, 1.5 * r_scale, 0.05 * r_scale]),
            "gps": DiagonalCovariance([0.3, 0.3]),
        },
    )


@pytest.fixture(scope="module")
def data():
    torch.set_default_dtype(torch.float64)
    # Each test at 95 % fails a consistent filter 5 % of the time, so with three sensors'
    # tests some seeds fail the truth (2 of seeds 0-7 do): seed 0 is one that passes.
    return camera_data(two_sensor_filter(), batch=16, steps=40, seed=0)


def test_run_per_sensor_sums_to_the_filter(data):
    ekf = two_sensor_filter()
    args = (
        data["controls"],
        {n: data[f"meas_{n}"] for n in ("camera", "gps")},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        {n: data[f"mask_{n}"] for n in ("camera", "gps")},
    )
    run = run_per_sensor(ekf, *args)
    ref = ekf(*args)
    torch.testing.assert_close(run.nis["camera"] + run.nis["gps"], ref.nis, rtol=0, atol=1e-12)
    torch.testing.assert_close(run.count["camera"] + run.count["gps"], ref.count)
    torch.testing.assert_close(run.mean, ref.mean, rtol=0, atol=0)
    assert (run.count["gps"] == 2).all() and run.count["camera"].sum() > 0


def test_check_passes_with_the_truth_and_fails_with_wrong_noise(data):
    good = check_consistency(two_sensor_filter(), data)
    assert [t.name for t in good.tests] == ["NIS[camera]", "NIS[gps]", "NEES"]
    assert good.passed, format_consistency(good)
    bad = check_consistency(two_sensor_filter(r_scale=3.0), data)
    camera = bad.tests[0]
    assert not bad.passed and not camera.overall_pass
    assert camera.ratio < camera.interval[0]  # R too large: NIS too small
    text = format_consistency(bad, "wrong R")
    assert "wrong R: FAIL" in text and "95 % level" in text


def test_check_command_exit_status(tmp_path, data):
    path = tmp_path / "d.npz"
    save_data(path, data)
    good, _ = export_params(two_sensor_filter(), tmp_path / "good.yaml", 0.1)
    bad, _ = export_params(two_sensor_filter(q_scale=3.0), tmp_path / "bad.yaml", 0.1)
    main(["check", "--params", str(good), "--input", str(path)])  # exit 0: returns
    with pytest.raises(SystemExit) as err:
        main(["check", "--params", str(bad), "--input", str(path), "--level", "0.99"])
    assert err.value.code == 1
