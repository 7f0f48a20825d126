"""Multi-process training through Lightning DDP (CPU, gloo): 2 processes, each filtering
its own shard of the sequences, learn the same values as 1 process."""

import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml
from helpers import first_trial_diverges, quiet_fit

from torchekf.errors import FilterDivergenceError
from torchekf.io import load_params
from torchekf.optim import LBFGS
from torchekf.report import parameter_values
from training.module import EKFLearner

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


def run_fit(
    config: Path,
    out: Path,
    devices: int,
    diverge_on: int | None = None,
    report: bool = True,
    callback: str = "FirstTrialDiverges",
) -> subprocess.CompletedProcess:
    """``python -m training fit`` in a subprocess (DDP launches its other rank by running
    the same command again). With ``diverge_on``, ``helpers.<callback>`` makes that
    rank's filter diverge (``FirstTrialDiverges``: its first line-search trial;
    ``HeldOutDiverges``: its held-out passes); ``report`` false leaves the end-of-fit
    report off."""
    args = [sys.executable, "-m", "training", "fit", "--config", str(config)]
    if diverge_on is not None:
        args += [f"--trainer.callbacks+=helpers.{callback}"]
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
    return subprocess.run(
        args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, check=False
    )


def fit(
    config: Path, out: Path, devices: int, diverge_on: int | None = None, report: bool = True
) -> tuple[dict[str, float], str]:
    """:func:`run_fit`, which must succeed; returns the exported learned values and the
    log."""
    proc = run_fit(config, out, devices, diverge_on, report)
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


def trainable(learner: EKFLearner) -> list[torch.Tensor]:
    return [p for p in learner.ekf.parameters() if p.requires_grad]


def learner_of_rank(optimizer, evaluations: int, others: float) -> EKFLearner:
    """A learner on linear_cv standing for rank 0 of 2: the loss's all-reduce adds the
    other rank's part (its summed loss ``others``, 3 sequences), the optimiser is
    ``optimizer(params)`` (None: the config's L-BFGS) and this is evaluation
    ``evaluations`` of the optimiser step."""
    spec = yaml.safe_load((ROOT / "configs" / "linear_cv.yaml").read_text())["model"]["filter"]
    learner = EKFLearner(filter=spec)
    inner = optimizer(trainable(learner)) if optimizer else learner.configure_optimizers()

    def reduce(parts, reduce_op):
        assert reduce_op == "sum"
        return parts + parts.new_tensor([others, 3.0])

    strategy = SimpleNamespace(reduce=reduce)
    learner._trainer = SimpleNamespace(
        world_size=2, global_rank=0, strategy=strategy, datamodule=None
    )
    learner._torch_optimizer = lambda: inner
    learner._evaluations = evaluations
    return learner


def test_where_a_rank_diverged_every_rank_steps_back_or_every_rank_raises():
    """The all-reduced loss is not finite (this rank's filter diverged, or another's):
    at an L-BFGS line-search trial every rank returns the wall, +∞ with zero gradients;
    at the start of a step, with Adam or with L-BFGS without a line search, every rank
    raises — the diverged rank its own error, the others one that says so."""
    own = FilterDivergenceError("the innovation covariance S", [2], 5, False, step=4)
    for diverged, others in ((own, 1.0), (None, math.inf)):
        learner = learner_of_rank(None, evaluations=2, others=others)
        loss = learner._wall() if diverged else learner.ekf.process_noise.matrix().sum()
        wall = learner._loss_of_all_ranks(loss, 5, diverged)
        assert float(wall.detach()) == math.inf
        wall.backward()
        params = trainable(learner)
        assert params and all(torch.equal(p.grad, torch.zeros_like(p)) for p in params)
    cases = [
        (None, 1),
        (lambda params: torch.optim.Adam(params, lr=0.1), 3),
        (lambda params: LBFGS(params, line_search_fn=None), 3),
    ]
    for optimizer, evaluations in cases:
        learner = learner_of_rank(optimizer, evaluations, others=1.0)
        with pytest.raises(FilterDivergenceError) as raised:
            learner._loss_of_all_ranks(learner._wall(), 5, own)
        assert raised.value is own
        learner = learner_of_rank(optimizer, evaluations, others=math.inf)
        loss = learner.ekf.process_noise.matrix().sum()
        with pytest.raises(RuntimeError, match="rank 0: .* a rank's filter diverged"):
            learner._loss_of_all_ranks(loss, 5, None)


def test_a_held_out_filter_that_diverges_on_one_rank_stops_every_rank_with_its_reason(tmp_path):
    """Rank 1's held-out filter diverges at the first validation: both ranks stop with
    an error that says so — rank 1 its own FilterDivergenceError, rank 0 one naming
    rank 1 — rather than rank 0 failing in the metrics' all-reduce on a closed
    connection (or waiting in it)."""
    config = small_config(tmp_path)
    proc = run_fit(config, tmp_path / "two", 2, 1, report=False, callback="HeldOutDiverges")
    log = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "MEMBER: 2/2" in log
    assert "FilterDivergenceError" in log and "step 5" in log, log[-3000:]
    assert "rank 0: the held-out filter diverged on rank(s) 1 of 2" in log, log[-3000:]
    assert "onnection closed" not in log and "Connection reset" not in log, log[-3000:]


def test_where_a_held_out_filter_diverged_every_rank_raises():
    """The validation's all-reduce of the diverged ranks: none diverged, nothing raised;
    this rank diverged, its own error; another did, an error naming that rank."""
    own = FilterDivergenceError("the predicted covariance P", [1], 8, False, step=5)
    for diverged, others, expected in ((None, 0.0, None), (own, 0.0, own), (None, 1.0, "1")):
        learner = learner_of_rank(None, evaluations=1, others=0.0)

        def reduce(flags, reduce_op, others=others):
            assert reduce_op == "sum" and flags.shape == (2,)
            return flags + flags.new_tensor([0.0, others])

        learner._trainer.strategy = SimpleNamespace(reduce=reduce)
        if expected is None:
            learner._raise_where_a_rank_diverged(diverged)
        elif expected is own:
            with pytest.raises(FilterDivergenceError) as raised:
                learner._raise_where_a_rank_diverged(diverged)
            assert raised.value is own
        else:
            with pytest.raises(RuntimeError, match=r"rank 0: .*diverged on rank\(s\) 1 of 2"):
                learner._raise_where_a_rank_diverged(diverged)
