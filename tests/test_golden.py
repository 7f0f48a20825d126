"""Behaviour pinned across refactors: every config and every built-in sensor, rebuilt from
its spec, simulates the same data and filters it to the same means, covariances,
log-likelihoods, NIS and gradients (w.r.t. every learnable parameter) as the golden
outputs in ``tests/data/golden`` (written by ``tests/golden/make_golden.py``), to 1e-12.
"""

from __future__ import annotations

import pytest
import torch
from golden.make_golden import FORMS, ROOT, run
from golden.scenarios import CONFIGS, SCENARIOS, golden_path
from safetensors.torch import load_file

from torchekf.sim import simulate_from_spec
from torchekf.spec import build_filter

TOL = {"rtol": 1e-12, "atol": 1e-12}
NAMES = sorted(SCENARIOS())

# Parameters renamed by the model contract (params format 2): sensor offsets and lever arms
# are the translation of the sensor's mount. An offset (o_x, o_y) is the mount's x, y; its
# z must get no gradient (a planar range / bearing does not see it).
MOUNT = "mount.translation"
# The camera's skew offset is a 1-vector since the files were written as a scalar (a
# compiled step reads no 0-d tensor): its one entry is compared with their scalar.
SKEW = "intrinsics.skew_offset"


def with_golden_names(out: dict[str, torch.Tensor], golden: set[str]) -> dict[str, torch.Tensor]:
    """``out`` with the golden files' parameter names and shapes (see MOUNT, SKEW)."""
    result = {}
    for key, value in out.items():
        if key.endswith(SKEW):
            assert value.shape == (1,), key
            value = value[0]
        prefix = key.removesuffix(MOUNT)
        if prefix != key and f"{prefix}sensor_offset" in golden:
            assert value[2] == 0, f"{key}: the offset's z got a gradient"
            key, value = f"{prefix}sensor_offset", value[:2]
        elif prefix != key and f"{prefix}lever_arm" in golden:
            key = f"{prefix}lever_arm"
        result[key] = value
    return result


def test_every_config_has_a_golden_scenario():
    configs = {p.stem for p in CONFIGS.glob("*.yaml")}
    assert configs, f"no config found in {CONFIGS}"
    assert configs <= set(NAMES)
    for name in NAMES:
        assert golden_path(name).is_file(), f"missing golden file for {name}"


@pytest.mark.parametrize("name", NAMES)
def test_simulation_matches_golden(name):
    spec, sim = SCENARIOS()[name]
    golden = load_file(str(golden_path(name)))
    data, _ = simulate_from_spec(sim, base_dir=ROOT / "configs")
    stored = {k[5:]: v for k, v in golden.items() if k.startswith("data.")}
    assert set(data) == set(stored)
    for key, value in data.items():
        torch.testing.assert_close(value, stored[key], equal_nan=True, msg=key, **TOL)


def assert_close_to_scale(value: torch.Tensor, expected: torch.Tensor, key: str) -> None:
    """max |value − expected| ≤ 1e-12 · max(1, max |expected|).

    Filter outputs are sums over steps and landmarks; another CPU's BLAS kernels order
    those sums differently (AMD EPYC vs the Intel Xeon that wrote the files: 6.8e-12
    on a log-likelihood tensor whose largest entry is 46), so an entry-wise 1e-12 is
    below what float64 reproduces across machines. A relative 1e-12 on the tensor's
    scale still catches any change of the algorithm."""
    assert value.shape == expected.shape, f"{key}: shape {value.shape} != {expected.shape}"
    scale = max(1.0, expected.abs().max().item())
    error = (value - expected).abs().max().item()
    assert error <= 1e-12 * scale, f"{key}: max error {error:.3g} > 1e-12 × {scale:.3g}"


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("name", NAMES)
def test_filter_outputs_and_gradients_match_golden(name, form):
    spec, _ = SCENARIOS()[name]
    golden = load_file(str(golden_path(name)))
    data = {k[5:]: v for k, v in golden.items() if k.startswith("data.")}
    ekf = build_filter(spec, base_dir=ROOT / "configs", dtype=torch.float64)
    out = with_golden_names(run(ekf, data, form), set(golden))
    expected = {k: v for k, v in golden.items() if k.startswith(f"{form}.")}
    assert set(out) == set(expected), "outputs or learnable parameters differ"
    for key, value in out.items():
        assert_close_to_scale(value, expected[key], key)
