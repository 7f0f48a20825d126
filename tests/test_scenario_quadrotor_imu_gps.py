"""Reduced run of the ``quadrotor_imu_gps`` learning scenario (issue 3): quadrotor
dynamics with the acceleration and random-walk IMU biases as states, a 50 Hz IMU and a
10 Hz GPS (multi-rate through the masks). From the default config's wrong start (every
learned σ ×3 / ÷3) it learns the velocity, gyro-bias and accel-bias process noise and
both sensors' R, while the σ the config fixes stay exactly where they are.

Tolerances: the reduced run has half the default data (256 instead of 512 sequences of
100 steps) and 1 epoch (measured on these data: every learned σ after 1 epoch is within
0.2 % of its value after 2 — worst errors Q +4.0 %, R −0.85 % against +3.9 % and
−0.84 % — at half the time). The default run's worst
learned σ error is ≈ 4 % (horizontal velocity noise, the least informed parameter:
its sampling error is ≈ 2–2.6 %); with half the data that grows by √2, so σ are held to
10 % and R (far better informed, ≤ 1 % by default) to 3 %.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from helpers import quiet_fit

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "quadrotor_imu_gps.yaml"


def test_quadrotor_learns_process_noise_biases_and_both_sensor_noises(tmp_path):
    extra = [
        "--trainer.max_epochs",
        "1",
        "--data.simulation.num_sequences",
        "256",
        "--data.num_val_sequences",
        "16",
    ]
    summary = quiet_fit(CONFIG, tmp_path, *extra).model.summary
    learned, true, initial = summary["learned"], summary["true"], summary["initial"]
    cfg = yaml.safe_load(CONFIG.read_text())
    fixed = cfg["model"]["filter"]["process_noise"]["fixed"]
    fixed_keys = [k for k in learned if k.endswith("(fixed)")]
    assert len(fixed_keys) == len(fixed) == 12
    for key in fixed_keys:
        assert learned[key] == initial[key], key  # not learned: bit-identical
    stds = [k for k in learned if ".std[" in k and not k.endswith("(fixed)")]
    q_keys = [k for k in stds if k.startswith("Q.")]
    r_keys = [k for k in stds if k.startswith("R.")]
    assert len(q_keys) == 9 and len(r_keys) == 9  # v, b_g, b_a; gyro, accel, GPS
    for key in q_keys + r_keys:
        assert initial[key] == pytest.approx(3 * true[key]) or initial[key] == pytest.approx(
            true[key] / 3
        ), key
    for key in q_keys:
        assert learned[key] == pytest.approx(true[key], rel=0.10), key
    for key in r_keys:
        assert learned[key] == pytest.approx(true[key], rel=0.03), key
    held_out = summary["held_out"]
    assert held_out["position_rmse"] < 1.02 * summary["held_out_true_params"]["position_rmse"]
    assert held_out["nis_ratio"] == pytest.approx(1.0, abs=0.1)
