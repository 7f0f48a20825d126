"""Multi-process training through Lightning DDP (CPU, gloo): 2 processes, each filtering
its own shard of the sequences, learn the same values as 1 process."""

import os
import subprocess
import sys
from pathlib import Path

import yaml
from helpers import first_trial_diverges, quiet_fit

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


def fit(
    config: Path, out: Path, devices: int, diverge_on: int | None = None, report: bool = True
) -> tuple[dict[str, float], str]:
    """``python -m training fit`` in a subprocess (DDP launches its other rank by running
    the same command again); returns the exported learned values and the log. With
    ``diverge_on``, that rank's first line-search trial diverges
    (``helpers.FirstTrialDiverges``); ``report`` false leaves the end-of-fit report off."""
    args = [sys.executable, "-m", "training", "fit", "--config", str(config)]
    if diverge_on is not None:
        args += ["--trainer.callbacks+=helpers.FirstTrialDiverges"]
        args += [f"--trainer.callbacks.rank={diverge_on}"]
    args += ["--trainer.default_root_dir", str(out), "--trainer.devices", str(devices)]
    args += ["--trainer.strategy", "ddp" if devices > 1 else "auto"]
    args += ["--trainer.enable_progress_bar", "false", "--trainer.logger", "false"]
    args += ["--model.export_path", str(out / "learned.yaml"), "--model.num_threads", "1"]
    # Under DDP the end-of-fit report (standard errors, plots, export) is rank 0's: on.
    shown = "true" if devices > 1 and report else "false"
    args += ["--model.standard_errors", shown, "--model.plots", shown]
    tests = str(ROOT / "tests")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": tests}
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


def test_a_trial_that_diverges_on_one_rank_steps_back_on_every_rank(tmp_path, monkeypatch, capsys):
    """Rank 1's filter diverges at the fit's first line-search trial: both ranks see the
    same wall (+∞) and step back alike, as one process (here, in this one) does from the
    same divergence — the same learned values to 1e-8, the trial reported once (rank 0),
    no rank left waiting in a collective."""
    config = small_config(tmp_path)
    two, log = fit(config, tmp_path / "two", 2, diverge_on=1, report=False)
    first_trial_diverges(monkeypatch)
    quiet_fit(config, tmp_path / "one", "--model.num_threads", "1")
    ekf, _ = load_params(tmp_path / "one" / "learned.yaml")
    one = parameter_values(ekf, learnable_only=True)
    assert "MEMBER: 2/2" in log
    report = "epoch 0: 1 line-search trial(s) made the filter diverge"
    assert capsys.readouterr().out.count(report) == 1
    assert log.count(report) == 1, log[-3000:]
    assert set(one) == set(two)
    for name, value in one.items():
        assert abs(two[name] - value) <= 1e-8 * abs(value), (name, value, two[name])
