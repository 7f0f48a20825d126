"""A sensor written outside the library (tests/example_compass.py) plugs into specs,
simulation, filtering, learning and export without touching the filter."""

from __future__ import annotations

import math

import torch

from torchekf.io import export_params, load_params
from torchekf.sim import simulate_from_spec
from torchekf.spec import build_filter
from training.module import filter_loss, run_filter


def spec(compass_std: float, q_std: list[float]) -> dict:
    return {
        "motion": {"class": "DifferentialDrive"},
        "process_noise": {"std": q_std},
        "sensors": {
            "compass": {
                "model": {"class": "example_compass.Compass", "bias": 0.1},
                "noise": {"std": [compass_std]},
            },
            "gps": {
                "model": {"class": "LinearObservation", "matrix": [[1, 0, 0], [0, 1, 0]]},
                "noise": {"std": [0.3, 0.3], "learnable": False},
            },
        },
    }


def test_user_sensor_filters_learns_and_exports(tmp_path):
    sim = {
        "num_sequences": 32,
        "num_steps": 100,
        "dt": 0.1,
        "seed": 0,
        "filter": spec(0.05, [0.02, 0.02, 0.01]),
        "controls": {"mean": [1.0, 0.3], "amplitude": [0.3, 0.5]},
        "initial_state": {"low": [-1, -1, -math.pi], "high": [1, 1, math.pi]},
        "initial_std": [0.1, 0.1, 0.1],
    }
    data, true_filter = simulate_from_spec(sim)
    # Wrapped residuals: measurements near ±π stay consistent.
    result = run_filter(true_filter, data)
    assert abs(result.nis.sum() / result.count.sum() - 1) < 0.05
    ekf = build_filter(spec(0.15, [0.02, 0.02, 0.01]))
    params = [ekf.measurement_noise["compass"].log_std]
    opt = torch.optim.LBFGS(params, max_iter=30, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = filter_loss(ekf, run_filter(ekf, data), data, "innovation_nll")
        loss.backward()
        return loss

    opt.step(closure)
    learned = ekf.measurement_noise["compass"].std().item()
    assert abs(learned / 0.05 - 1) < 0.05
    yaml_path, _ = export_params(ekf, tmp_path / "p.yaml", dt=0.1)
    again, _ = load_params(yaml_path)
    assert again.measurement_noise["compass"].std().item() == learned
