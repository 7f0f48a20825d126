"""Every scenario in configs/ stays finite in float32 over 1,000-step sequences: values
of the filter and the gradients of the innovation NLL, from the wrong initial values
the training starts at and from the true ones."""

from __future__ import annotations

import pytest
import torch
import yaml
from helpers import config_paths

from torchekf.sim import simulate_from_spec
from torchekf.spec import build_filter
from training.module import filter_loss, run_filter

CONFIGS = config_paths()


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_float32_thousand_steps_finite(config):
    torch.set_default_dtype(torch.float32)
    cfg = yaml.safe_load(config.read_text())
    sim = {**cfg["data"]["simulation"], "num_sequences": 2, "num_steps": 1000}
    data, true_filter = simulate_from_spec(sim)
    assert data["controls"].dtype == torch.float32
    batch = dict(data)
    for ekf in (true_filter, build_filter(cfg["model"]["filter"], dtype=torch.float32)):
        result = run_filter(ekf, batch)
        names = ["mean", "cov", "log_likelihood", "nis"]
        if getattr(result, "landmarks", None) is not None:  # EKF-SLAM: the map too
            names += ["landmarks", "landmark_cov", "final_cov"]
            assert result.landmark_active[:, -1].any()
        for name in names:
            assert torch.isfinite(getattr(result, name)).all(), name
        assert result.count.sum() > 0
        loss = filter_loss(ekf, result, batch, "innovation_nll")
        loss.backward()
        for name, p in ekf.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
