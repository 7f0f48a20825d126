"""The simulator's manifold initial state ``initial_state: {mean, spread}``:
x_{−1} = retract(mean, δ), δ ~ U(−spread, spread), valid SE(3) poses (the ambient box
``{low, high}`` keeps working for vector states, see ``test_sim.py``)."""

from __future__ import annotations

import pytest
import torch
import yaml
from helpers import CONFIG_DIR

from torchekf.lie_spaces import SE3Space
from torchekf.sim import simulate_from_spec
from torchekf.spec import ConfigError

CONFIG = CONFIG_DIR / "se3_odometry_stereo.yaml"
IDENTITY = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def se3_spec(**changes):
    spec = yaml.safe_load(open(CONFIG))["data"]["simulation"]
    spec.update(num_sequences=256, num_steps=2, initial_std=[1e-9] * 6, **changes)
    return spec


def test_mean_spread_draws_valid_poses_uniform_in_the_tangent_box():
    mean = SE3Space().retract(
        torch.tensor(IDENTITY), torch.tensor([1.0, -2.0, 3.0, 0.3, -0.2, 0.1])
    )
    spread = torch.tensor([1.0, 0.5, 2.0, 0.1, 0.2, 0.3])
    spec = se3_spec(initial_state={"mean": mean.tolist(), "spread": spread.tolist()})
    data, _ = simulate_from_spec(spec)
    x0 = data["initial_mean"]  # = retract(x_{−1}, 1e-9 ξ) ≈ x_{−1}
    rot = SE3Space.rotation(x0)
    eye = torch.eye(3).expand_as(rot)
    assert torch.allclose(rot @ rot.mT, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(256), atol=1e-10)
    delta = SE3Space().local(mean.expand(256, 12), x0)
    assert (delta.abs() <= spread * (1 + 1e-6) + 1e-8).all()
    # uniform: both signs and near-edge values of every component, mean ≈ 0
    assert (delta.max(0).values > 0.8 * spread).all()
    assert (delta.min(0).values < -0.8 * spread).all()
    assert (delta.mean(0).abs() < 0.15 * spread).all()
    # seeded
    again, _ = simulate_from_spec(spec)
    assert torch.equal(again["initial_mean"], x0)


def test_zero_spread_starts_every_sequence_at_the_mean():
    spec = se3_spec(initial_state={"mean": IDENTITY, "spread": [0.0] * 6})
    data, _ = simulate_from_spec(spec)
    assert torch.allclose(data["initial_mean"], torch.tensor(IDENTITY).expand(256, 12), atol=1e-8)


@pytest.mark.parametrize(
    ("init", "match"),
    [
        ({"mean": IDENTITY}, r"missing key\(s\) \['spread'\]"),
        ({"mean": IDENTITY, "spread": [0.1] * 6, "low": [0.0]}, r"unknown key\(s\) \['low'\]"),
        ({"mean": IDENTITY[:9], "spread": [0.1] * 6}, "12 finite"),
        ({"mean": IDENTITY, "spread": [0.1] * 3}, "6 tangent half-widths"),
        ({"mean": IDENTITY, "spread": [0.1, -0.1, 0.1, 0.1, 0.1, 0.1]}, ">= 0"),
        ({"mean": [2.0] + IDENTITY[1:], "spread": [0.1] * 6}, "not a valid point"),
        ({"mean": [-1.0] + IDENTITY[1:], "spread": [0.1] * 6}, "a reflection"),
        ({"low": [0.0] * 12}, r"missing key\(s\) \['high'\]"),
        ({"low": [1.0] * 12, "high": [0.0] * 12}, "low <= high with 12 values"),
    ],
)
def test_bad_initial_state_is_a_config_error(init, match):
    with pytest.raises(ConfigError, match=match):
        simulate_from_spec(se3_spec(initial_state=init))
