"""float32 against float64: every config's true filter gives the same beliefs and
likelihoods in float32 (to a small fraction of the posterior σ), and a reduced
``linear_cv`` training run in float32 learns the float64 values to within 1 %."""

from __future__ import annotations

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, config_paths, quiet_fit, run_npz

from torchekf.io import load_params
from torchekf.sim import simulate_from_spec
from torchekf.spec import build_filter


@pytest.mark.parametrize("config", config_paths(), ids=lambda p: p.stem)
def test_float32_filter_matches_float64(config):
    """Bounds ≥ 10× the worst measured over the six configs (2 × 100 steps): mean errors
    ≤ 9.0e-4 σ (quadrotor), covariance errors ≤ 7.4e-6 σ_i σ_j, per-step log-likelihood
    errors ≤ 1.3e-5 of max(1, |log p|)."""
    sim = yaml.safe_load(config.read_text())["data"]["simulation"]
    sim.update(num_sequences=2, num_steps=100)
    data, exact = simulate_from_spec(sim)
    single = build_filter(sim["filter"], dtype=torch.float32)
    data32 = {k: v.float() if v.is_floating_point() else v for k, v in data.items()}
    with torch.no_grad():
        ref, res = run_npz(exact, data), run_npz(single, data32)
    assert res.mean.dtype == torch.float32 and res.count.sum() > 0
    std = ref.cov.diagonal(dim1=-2, dim2=-1).sqrt()
    err = exact.motion.state_space.local(ref.mean, res.mean.double())
    assert (err / std).abs().max() < 1e-2
    assert (
        (res.cov.double() - ref.cov) / (std[..., :, None] * std[..., None, :])
    ).abs().max() < 1e-4
    ll_err = (res.log_likelihood.double() - ref.log_likelihood).abs()
    assert (ll_err / ref.log_likelihood.abs().clamp_min(1.0)).max() < 2e-4


def test_float32_training_learns_the_float64_values(tmp_path):
    """linear_cv on 64 × 100 steps, 4 L-BFGS epochs, once per dtype (measured: ≤ 2e-4 apart)."""
    args = [
        "--data.simulation.num_sequences",
        "64",
        "--data.simulation.num_steps",
        "100",
        "--data.num_val_sequences",
        "4",
        "--trainer.max_epochs",
        "4",
    ]
    fits = {}
    for dtype in ("float64", "float32"):
        cli = quiet_fit(
            CONFIG_DIR / "linear_cv.yaml",
            tmp_path / dtype,
            *args,
            "--model.dtype",
            dtype,
            "--data.dtype",
            dtype,
        )
        assert cli.datamodule.train_data["controls"].dtype == getattr(torch, dtype)
        assert all(p.dtype == getattr(torch, dtype) for p in cli.model.ekf.parameters())
        fits[dtype] = cli.model.summary
    learned64, learned32 = fits["float64"]["learned"], fits["float32"]["learned"]
    initial, true = fits["float64"]["initial"], fits["float64"]["true"]
    assert len(learned64) == 6
    for key, value in learned64.items():
        assert abs(initial[key] / true[key] - 1) > 0.5, key  # started far (×3 or ÷3)
        assert learned32[key] == pytest.approx(value, rel=0.01), key


def test_float32_camera_training_reaches_a_stationary_point(tmp_path):
    """8 × 50 steps, 6 epochs in float32 (its default line search, approximate Wolfe:
    torchekf.optim); the float64 gradient of the run's own objective — its training
    data, simulated in float32, and the learned values, both read into float64 — must be
    small. Measured: max |∂L/∂θ| = 3.2e-4; the float64 run of the same epochs reaches
    8.3e-5, and torch's strong-Wolfe search in float32 stalls at 3.4e-2 (its sufficient-
    decrease test compares loss values that float32 round-off blurs). The float64-simulated
    data are not that objective: on them the float32 run measures 1.4e-3."""
    config = CONFIG_DIR / "diffdrive_camera.yaml"
    size = ["--data.simulation.num_sequences", "8", "--data.simulation.num_steps", "50"]
    cli = quiet_fit(
        config,
        tmp_path,
        *size,
        "--data.num_val_sequences",
        "2",
        "--trainer.max_epochs",
        "6",
        "--model.dtype",
        "float32",
        "--data.dtype",
        "float32",
    )
    data = cli.datamodule.train_data
    assert data["controls"].dtype == torch.float32
    data = {k: v.double() if v.is_floating_point() else v for k, v in data.items()}
    learned, _ = load_params(tmp_path / "learned.yaml", dtype=torch.float64)
    res = run_npz(learned, data)
    (-res.log_likelihood.mean()).backward()
    grad = torch.cat([p.grad.flatten() for p in learned.parameters() if p.requires_grad])
    assert grad.abs().max() < 1e-3
