"""Reduced run of the ``se3_odometry_stereo`` learning scenario (issue 3): SE(3) odometry
+ a rectified stereo camera on 20 landmarks; from the default config's wrong start
(diagonal Q with σ ×3 / ÷3, f ±10 %, c ±20 px, baseline +10 %) it learns the full 6 × 6
Q (σ and correlations), R (3 σ), the intrinsics and the baseline on 192 sequences × 25
steps.

Tolerances: the reduced run has half the default data (4 800 instead of 9 600 steps).
The default run (384 × 25, 4 epochs) gave errors ≤ 2.7 % (σ), ≤ 0.039 (correlations),
0.02 % (f), 0.09 px (c), 0.05 % (b). Bounds: baseline 1.5 %, f 0.5 %, c 1.5 px, σ 10 %,
correlations 0.07 (√2 × the default's worst, plus margin), held-out RMSE within 2 % of
the true-parameter filter.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from helpers import quiet_fit

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "se3_odometry_stereo.yaml"


def test_se3_stereo_learns_noise_intrinsics_and_baseline_on_a_reduced_run(tmp_path):
    extra = [
        "--data.simulation.num_sequences",
        "192",
        "--data.num_val_sequences",
        "16",
    ]
    summary = quiet_fit(CONFIG, tmp_path, *extra).model.summary
    learned, true, initial = summary["learned"], summary["true"], summary["initial"]
    cfg = yaml.safe_load(CONFIG.read_text())
    true_camera = cfg["data"]["simulation"]["filter"]["sensors"]["stereo"]["model"]
    assert true["stereo.baseline"] == pytest.approx(true_camera["baseline"])
    assert initial["stereo.baseline"] == pytest.approx(1.1 * true_camera["baseline"])
    assert learned["stereo.baseline"] == pytest.approx(true["stereo.baseline"], rel=0.015)
    for key in ("stereo.fx", "stereo.fy"):
        assert learned[key] == pytest.approx(true[key], rel=0.005), key
    for key in ("stereo.cx", "stereo.cy"):
        assert learned[key] == pytest.approx(true[key], abs=1.5), key
    stds = [k for k in true if ".std[" in k]
    assert len(stds) == 9  # Q (6) and R (u, v, disparity)
    for key in stds:
        assert learned[key] == pytest.approx(true[key], rel=0.10), key
    corrs = [k for k in true if k.startswith("Q.corr[")]
    assert len(corrs) == 15 and all(initial[k] == 0 for k in corrs)
    assert sum(abs(true[k]) > 0.1 for k in corrs) == 3  # the three correlated pairs
    for key in corrs:
        assert learned[key] == pytest.approx(true[key], abs=0.07), key
    rmse = summary["held_out"]["position_rmse"]
    assert rmse < 1.02 * summary["held_out_true_params"]["position_rmse"]
