"""Multi-process training through Lightning DDP (CPU, gloo): 2 processes, each filtering
its own shard of the sequences, learn the same values as 1 process."""

import os
import subprocess
import sys
from pathlib import Path

import yaml

from torchekf.io import load_params
from torchekf.report import parameter_values

ROOT = Path(__file__).resolve().parents[1]


def small_config(tmp_path: Path) -> Path:
    """configs/linear_cv.yaml on 13 sequences × 60 steps (13: the shards are uneven, 7
    and 6), 3 L-BFGS epochs."""
    config = yaml.safe_load((ROOT / "configs" / "linear_cv.yaml").read_text())
    config["trainer"]["max_epochs"] = 3
    config["data"]["simulation"].update(num_sequences=13, num_steps=60)
    config["data"]["num_val_sequences"] = 4
    path = tmp_path / "linear_cv_small.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def fit(config: Path, out: Path, devices: int) -> tuple[dict[str, float], str]:
    """``python -m training fit`` in a subprocess (DDP launches its other rank by running
    the same command again); returns the exported learned values and the log."""
    args = [sys.executable, "-m", "training", "fit", "--config", str(config)]
    args += ["--trainer.default_root_dir", str(out), "--trainer.devices", str(devices)]
    args += ["--trainer.strategy", "ddp" if devices > 1 else "auto"]
    args += ["--trainer.enable_progress_bar", "false", "--trainer.logger", "false"]
    args += ["--model.export_path", str(out / "learned.yaml"), "--model.num_threads", "1"]
    # Under DDP the end-of-fit report (standard errors, plots, export) is rank 0's: on.
    report = "true" if devices > 1 else "false"
    args += ["--model.standard_errors", report, "--model.plots", report]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, check=False
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    ekf, _ = load_params(out / "learned.yaml")
    return parameter_values(ekf, learnable_only=True), log


def test_two_processes_learn_the_same_values_as_one(tmp_path):
    config = small_config(tmp_path)
    one, _ = fit(config, tmp_path / "one", 1)
    two, log = fit(config, tmp_path / "two", 2)
    assert "MEMBER: 2/2" in log  # the second rank did run
    assert log.count("standard errors (training data)") == 1  # rank 0 reported, once
    assert (tmp_path / "two" / "learned.safetensors").is_file()
    assert set(one) == set(two)
    initial = yaml.safe_load(config.read_text())["model"]["filter"]["process_noise"]["std"]
    assert abs(one["Q.std[px]"] / initial[0] - 1) > 0.1, one  # the fit moved the values
    for name, value in one.items():
        assert abs(two[name] - value) <= 1e-8 * abs(value), (name, value, two[name])
