"""The parameter table: names, fixed σ marked and reported against the truth, errors in
per cent (pixels for principal points)."""

from __future__ import annotations

import pytest

from torchekf.report import format_table, parameter_values
from torchekf.spec import build_filter


def spec(q_std, fixed=()):
    return {
        "motion": {"class": "ConstantVelocity", "num_axes": 1},
        "process_noise": {"std": q_std, "fixed": list(fixed)},
        "sensors": {
            "pos": {
                "model": {"class": "LinearObservation", "matrix": [[1.0, 0.0]]},
                "noise": {"std": [0.5]},
            }
        },
    }


def test_fixed_sigma_are_marked_and_compared_with_the_truth():
    model = build_filter(spec([0.2, 0.3], fixed=[0]))
    true = build_filter(spec([0.2, 0.1]))
    names = model.motion.tangent_names
    learned, truth = parameter_values(model), parameter_values(true)
    assert list(learned) == [f"Q.std[{names[0]}] (fixed)", f"Q.std[{names[1]}]", "R.pos.std[0]"]
    assert learned[f"Q.std[{names[0]}] (fixed)"] == pytest.approx(0.2)
    table = format_table(learned, learned, truth).splitlines()
    fixed_row = next(r for r in table if "(fixed)" in r).split()
    assert fixed_row[-4:] == ["0.2", "0.2", "0.2", "fixed"]  # true, initial, learned, error
    free_row = next(r for r in table if f"Q.std[{names[1]}]" in r).split()
    assert free_row[-1] == "%" and free_row[-2] == "+200.00"


def test_full_covariance_reports_correlations_with_absolute_errors():
    q = [[0.04, 0.006], [0.006, 0.01]]  # σ = (0.2, 0.1), ρ = 0.3
    full = spec([0.2, 0.1])
    full["process_noise"] = {"matrix": q}
    model = build_filter(full)
    names = model.motion.tangent_names
    values = parameter_values(model)
    key = f"Q.corr[{names[0]},{names[1]}]"
    assert values[key] == pytest.approx(0.3)
    assert values[f"Q.std[{names[0]}]"] == pytest.approx(0.2)
    truth = dict(values, **{key: 0.25})
    row = next(r for r in format_table(values, None, truth).splitlines() if key in r)
    assert row.split()[-1] == "+0.050"
