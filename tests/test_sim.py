"""The simulator: shapes, seeds, masks, and noise statistics that match Q and R."""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, camera_filter

from torchekf.sim import simulate, simulate_from_spec, smooth_controls
from torchekf.spec import ConfigError

CONFIG = CONFIG_DIR / "diffdrive_camera.yaml"


def small_spec(**changes):
    spec = yaml.safe_load(open(CONFIG))["data"]["simulation"]
    spec.update(num_sequences=16, num_steps=40, **changes)
    return spec


def test_shapes_nan_where_masked_and_mask_equals_visibility():
    data, ekf = simulate_from_spec(small_spec())
    assert data["controls"].shape == (16, 40, 2)
    assert data["states"].shape == (16, 40, 3)
    assert data["meas_camera"].shape == (16, 40, 60, 3)
    assert data["mask_camera"].shape == (16, 40, 60) and data["mask_camera"].dtype == torch.bool
    assert data["initial_cov"].shape == (16, 3, 3)
    mask = data["mask_camera"]
    assert torch.isnan(data["meas_camera"][~mask]).all()
    assert torch.isfinite(data["meas_camera"][mask]).all()
    cam = ekf.sensors["camera"]
    assert torch.equal(mask, cam.visible(data["states"]))
    assert 1.0 < mask.sum(-1).float().mean() < 10.0  # several landmarks in view per step


def test_seeded_and_reproducible():
    a, _ = simulate_from_spec(small_spec())
    b, _ = simulate_from_spec(small_spec())
    c, _ = simulate_from_spec(small_spec(), seed=7)
    for key in a:
        assert torch.equal(a[key].nan_to_num(-1.0), b[key].nan_to_num(-1.0)), key
    assert not torch.equal(a["states"], c["states"])


def test_noise_statistics_match_q_and_r():
    ekf = camera_filter(full_r=True)
    gen = torch.Generator().manual_seed(0)
    batch, steps = 64, 60
    controls = torch.stack((torch.ones(batch, steps), 0.4 * torch.ones(batch, steps)), -1)
    x0 = torch.zeros(batch, 3)
    data = simulate(ekf, controls, x0, torch.tensor([0.1, 0.1, 0.1]), 0.1, generator=gen)
    states = data["states"]
    prev = torch.cat((x0[:, None], states[:, :-1]), 1)
    space = ekf.motion.state_space
    w = space.local(ekf.motion(prev, controls, 0.1), states).reshape(-1, 3)
    q = ekf.process_noise.matrix()
    sample_q = w.T @ w / w.shape[0]
    # Sampling error of a covariance entry with N samples is ~ sqrt(2/N) relative.
    tol = 5 * math.sqrt(2 / w.shape[0])
    torch.testing.assert_close(sample_q.diagonal() / q.diagonal(), torch.ones(3), rtol=0, atol=tol)
    cam = ekf.sensors["camera"]
    mask = data["mask_camera"]
    v = (data["meas_camera"] - cam(states))[mask]
    r = ekf.measurement_noise["camera"].matrix()
    sample_r = v.T @ v / v.shape[0]
    tol = 5 * math.sqrt(2 / v.shape[0])
    torch.testing.assert_close(
        sample_r / (r.diagonal()[:, None] * r.diagonal()[None]).sqrt(),
        r / (r.diagonal()[:, None] * r.diagonal()[None]).sqrt(),
        rtol=0,
        atol=tol,
    )
    # Prior: initial_mean − x0 ~ N(0, diag σ0²).
    e = (data["initial_mean"] - x0) / 0.1
    assert e.abs().max() < 5 and abs(e.std().item() - 1) < 0.3


def test_rates_make_a_sensor_measure_every_kth_step():
    data, _ = simulate_from_spec(small_spec(rates={"camera": 4}))
    counts = data["mask_camera"].sum((0, 2))
    assert (counts[1::4] == 0).all() and (counts[2::4] == 0).all() and (counts[3::4] == 0).all()
    assert (counts[0::4] > 0).all()


def test_smooth_controls_stay_within_amplitude_and_are_smooth():
    gen = torch.Generator().manual_seed(0)
    u = smooth_controls(8, 200, 0.1, [1.0, 0.2], [0.3, 0.1], (3.0, 20.0), generator=gen)
    assert u.shape == (8, 200, 2)
    assert ((u[..., 0] - 1.0).abs() <= 0.3 * math.sqrt(3) + 1e-12).all()
    assert (u[:, 1:] - u[:, :-1]).abs().max() < 0.3  # no jumps step to step


def test_simulation_spec_errors():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['num_seqs'\] in simulation"):
        simulate_from_spec({**small_spec(), "num_seqs": 3})
    with pytest.raises(ConfigError, match="simulation.dt: dt must be a finite number > 0"):
        simulate_from_spec(small_spec(dt=-1.0))
    with pytest.raises(ConfigError, match="controls.mean has 3 entries"):
        simulate_from_spec(
            small_spec(controls={"mean": [1.0, 0.0, 0.0], "amplitude": [0.0, 0.0, 0.0]})
        )
