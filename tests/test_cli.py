"""The ``torchekf`` console script: simulate, filter (batch inference), export."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import CONFIG_DIR

from torchekf.cli import main
from torchekf.io import export_params, load_data, load_params
from torchekf.sim import simulate_from_spec

CONFIG = CONFIG_DIR / "diffdrive_camera.yaml"


def small_config(tmp_path: Path) -> Path:
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["data"]["simulation"].update(num_sequences=5, num_steps=12)
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_simulate_then_filter_matches_the_library(tmp_path):
    cfg_path = small_config(tmp_path)
    data_path = tmp_path / "data.npz"
    params = tmp_path / "true_params.yaml"
    main(
        [
            "simulate",
            "--config",
            str(cfg_path),
            "--output",
            str(data_path),
            "--params-output",
            str(params),
        ]
    )
    sim = yaml.safe_load(cfg_path.read_text())["data"]["simulation"]
    expected, true_filter = simulate_from_spec(sim)
    data = load_data(data_path)
    assert torch.equal(data["states"], expected["states"])
    written, dt = load_params(params)
    assert dt == 0.1
    for key, value in true_filter.state_dict().items():
        assert torch.equal(written.state_dict()[key], value), key
    out_path = tmp_path / "est.npz"
    main(
        [
            "filter",
            "--params",
            str(params),
            "--input",
            str(data_path),
            "--output",
            str(out_path),
            "--batch-size",
            "2",
            "--quiet",
        ]
    )
    with np.load(out_path) as est:
        written_arrays = {k: est[k] for k in est.files}
    shapes = {"mean": (5, 12, 3), "cov": (5, 12, 3, 3), "log_likelihood": (5, 12), "nis": (5, 12)}
    assert {k: v.shape for k, v in written_arrays.items()} == shapes
    # The Python API on the same files, all sequences in one batch (the CLI ran chunks of 2).
    with torch.no_grad():
        ref = written(
            data["controls"],
            {"camera": data["meas_camera"]},
            data["initial_mean"],
            data["initial_cov"],
            dt,
            {"camera": data["mask_camera"]},
        )
    assert (ref.nis > 0).any()
    for key, value in written_arrays.items():
        np.testing.assert_allclose(value, getattr(ref, key).numpy(), rtol=1e-12, atol=1e-12)


def test_filter_refuses_a_dt_mismatch(tmp_path):
    cfg_path = small_config(tmp_path)
    data_path = tmp_path / "data.npz"
    main(
        ["simulate", "--config", str(cfg_path), "--output", str(data_path), "--num-sequences", "2"]
    )
    sim = yaml.safe_load(cfg_path.read_text())["data"]["simulation"]
    _, true_filter = simulate_from_spec(sim)
    params, _ = export_params(true_filter, tmp_path / "p.yaml", dt=0.05)
    with pytest.raises(SystemExit, match="the params were learned at dt = 0.05"):
        main(
            [
                "filter",
                "--params",
                str(params),
                "--input",
                str(data_path),
                "--output",
                str(tmp_path / "e.npz"),
                "--quiet",
            ]
        )


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "torchekf"
    out = subprocess.run([str(script), "--help"], capture_output=True, text=True, check=True)
    for command in ("simulate", "filter", "export"):
        assert command in out.stdout
