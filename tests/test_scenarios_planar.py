"""Reduced runs of the two planar learning scenarios (issue 3): the default configs' wrong
starts converge to the true geometry and noise on 64 sequences × 100 steps.

* ``ackermann_lidar``: Ackermann car + planar lidar (range, azimuth); learns Q, R and L.
* ``diffdrive_encoders_range_bearing``: encoder-driven differential drive + range-bearing
  beacons; learns Q, R, the wheel diameter D and the axle length ℓ.

Tolerances: with 1/8 of the default data (6 400 instead of 51 200 steps) the estimation
error grows by ≈ √8 ≈ 2.8. Over data seeds 0–7 the reduced runs gave geometry errors of at
most 0.47 % (L), 0.39 % (D) and 0.56 % (ℓ), σ errors of at most 5.5 % and held-out RMSE
within 0.2 % of the true-parameter filter; the bounds below (1 %, 10 %, 2 %) leave about a
factor of 2. L-BFGS converges in two epochs (for seeds 0–3 a third changed no value); the
third is kept as a margin and costs a single evaluation once converged.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from helpers import quiet_fit

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def reduced_fit(name: str, tmp_path: Path):
    return quiet_fit(
        CONFIGS / f"{name}.yaml",
        tmp_path,
        "--data.simulation.num_sequences",
        "64",
        "--data.simulation.num_steps",
        "100",
        "--data.num_val_sequences",
        "16",
        "--trainer.max_epochs",
        "3",
    )


def true_motion(name: str) -> dict:
    cfg = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    return cfg["data"]["simulation"]["filter"]["motion"]


def check_noise_and_rmse(summary: dict) -> None:
    learned, true = summary["learned"], summary["true"]
    stds = [k for k in true if ".std[" in k]
    assert len(stds) == 5  # Q (x, y, θ) and R (two components)
    for key in stds:
        assert learned[key] == pytest.approx(true[key], rel=0.10), key
    rmse = summary["held_out"]["position_rmse"]
    ref = summary["held_out_true_params"]["position_rmse"]
    assert rmse < 1.02 * ref


def test_ackermann_lidar_learns_wheelbase_and_noise_on_a_reduced_run(tmp_path):
    cli = reduced_fit("ackermann_lidar", tmp_path)
    summary = cli.model.summary
    wheelbase = true_motion("ackermann_lidar")["wheelbase"]
    assert summary["true"]["motion.wheelbase"] == pytest.approx(wheelbase)
    assert summary["initial"]["motion.wheelbase"] == pytest.approx(1.1 * wheelbase)
    assert summary["learned"]["motion.wheelbase"] == pytest.approx(wheelbase, rel=0.01)
    check_noise_and_rmse(summary)


def test_encoder_range_bearing_learns_wheel_diameter_axle_and_noise_on_a_reduced_run(
    tmp_path,
):
    cli = reduced_fit("diffdrive_encoders_range_bearing", tmp_path)
    true = true_motion("diffdrive_encoders_range_bearing")
    motion = cli.model.ekf.motion
    # The summary table has no wheel diameter (report.parameter_values lists only
    # wheelbase and axle_length), so D is read from the learned model itself.
    assert float(motion.wheel_diameter.detach()) == pytest.approx(true["wheel_diameter"], rel=0.01)
    assert float(motion.axle_length.detach()) == pytest.approx(true["axle_length"], rel=0.01)
    assert cli.model.summary["learned"]["motion.axle_length"] == pytest.approx(
        float(motion.axle_length.detach())
    )
    check_noise_and_rmse(cli.model.summary)
