"""What a fit leaves behind by default: CSV (and TensorBoard) logs with per-epoch values
and held-out metrics, the pictures, the deployed-format exports, and a report with the
consistency check before / after learning and standard errors."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from helpers import quiet_fit

from training.cli import default_loggers


@pytest.fixture(scope="module")
def fit(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    cli = quiet_fit(
        Path("configs/linear_cv.yaml"),
        root,
        "--data.simulation.num_sequences", "24",
        "--data.simulation.num_steps", "60",
        "--data.num_val_sequences", "8",
        "--trainer.max_epochs", "3",
        "--model.export_formats", "[robot_localization, tum]",
        "--model.standard_errors", "true",
        "--model.plots", "true",
    )  # fmt: skip
    return root, cli


def test_csv_log_has_per_epoch_values_and_held_out_metrics(fit):
    root, cli = fit
    (metrics,) = root.glob("csv/version_*/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    epochs = [r for r in rows if r["Q.std[px]"]]
    assert [int(r["epoch"]) for r in epochs] == [0, 1, 2]
    for key, value in cli.model.history[-1].items():
        assert float(epochs[-1][key]) == pytest.approx(value, rel=1e-6)  # logged as float32
    assert sum(1 for r in rows if r["val_nll"]) == 3 and any(r["val_rmse"] for r in rows)
    assert list(root.glob("tensorboard/version_*/events.out.tfevents.*"))
    assert [type(x).__name__ for x in default_loggers(str(root))] == [
        "CSVLogger",
        "TensorBoardLogger",
    ]


def test_pictures_exports_and_report(fit):
    root, cli = fit
    s = cli.model.summary
    names = sorted(Path(p).name for p in s["plots"])
    assert names == ["convergence.png", "innovations.png", "nis.png", "trajectory.png"]
    assert all(Path(p).stat().st_size > 5_000 for p in s["plots"])
    assert Path(s["plots"][0]).parent == next(root.glob("csv/version_*")) / "plots"
    exported = {Path(p).name for p in s["exports"]}
    assert {"robot_localization.yaml", "estimate_000.tum", "truth_007.tum"} <= exported
    # Held-out consistency: the deliberately wrong initial values fail, the learned pass.
    assert not s["consistency"]["initial"].passed
    assert s["consistency"]["learned"].passed and s["consistency"]["true"].passed
    assert set(s["standard_errors"]) == set(s["learned"])
    for key, se in s["standard_errors"].items():
        assert 0 < se < abs(s["learned"][key]) or not s["identifiable"][key], key
