"""Exact resume: a fit stopped after any epoch and resumed with ``--ckpt_path`` ends at
the same parameters as the uninterrupted fit (L-BFGS history included)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import first_trial_diverges, quiet_fit

# A resumed fit writes to a directory of its own (so that the two runs' files do not mix),
# and Lightning says that it will not carry the old directory's checkpoint list over.
pytestmark = pytest.mark.filterwarnings("ignore:The dirpath has changed:UserWarning")

CONFIG = Path("configs/linear_cv.yaml")
EPOCHS = 3
# Few sequences, and max_iter 4 so that no epoch converges: every epoch's L-BFGS step
# starts from the curvature pairs of the previous ones.
REDUCED = (
    "--data.simulation.num_sequences", "12",
    "--data.simulation.num_steps", "30",
    "--data.num_val_sequences", "4",
    "--model.optimizer", "{name: lbfgs, max_iter: 4, history_size: 10}",
    "--model.plots", "false",
)  # fmt: skip


def fit(root: Path, epochs: int, *extra: str):
    return quiet_fit(CONFIG, root, *REDUCED, "--trainer.max_epochs", str(epochs), *extra)


def state(cli) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in cli.model.ekf.state_dict().items()}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cli = fit(tmp_path_factory.mktemp("full"), EPOCHS)
    return state(cli), cli.model.history


@pytest.mark.parametrize("stop", [1, 2])
def test_resumed_fit_equals_the_uninterrupted_one(tmp_path, uninterrupted, stop):
    full, full_history = uninterrupted
    fit(tmp_path / "a", stop)
    ckpt_path = next((tmp_path / "a").rglob("*.ckpt"))
    ckpt = torch.load(ckpt_path, weights_only=False)
    lbfgs = ckpt["optimizer_states"][0]["state"][0]
    assert len(lbfgs["old_dirs"]) >= stop and {"d", "t", "H_diag", "prev_flat_grad"} <= set(lbfgs)
    resumed = fit(tmp_path / "b", EPOCHS, "--ckpt_path", str(ckpt_path))
    for key, value in state(resumed).items():
        torch.testing.assert_close(value, full[key], rtol=0, atol=1e-12, msg=key)
    assert resumed.model.history == full_history and len(full_history) == EPOCHS + 1
    assert full["process_noise.log_std"].ne(uninterrupted_start()).all()  # it did learn


def uninterrupted_start() -> torch.Tensor:
    import yaml

    std = yaml.safe_load(CONFIG.read_text())["model"]["filter"]["process_noise"]["std"]
    return torch.log(torch.tensor(std) - 1e-9)


def test_resume_without_the_lbfgs_state_differs(tmp_path, uninterrupted):
    """The control: the L-BFGS history is what makes the resume exact."""
    full, _ = uninterrupted
    fit(tmp_path / "a", 1)
    ckpt_path = next((tmp_path / "a").rglob("*.ckpt"))
    ckpt = torch.load(ckpt_path, weights_only=False)
    ckpt["optimizer_states"][0]["state"] = {}
    stripped = tmp_path / "stripped.ckpt"
    torch.save(ckpt, stripped)
    resumed = fit(tmp_path / "b", EPOCHS, "--ckpt_path", str(stripped))
    diff = max(
        (v - full[k]).abs().max().item()
        for k, v in state(resumed).items()
        if torch.is_floating_point(v)
    )
    assert diff > 1e-8


# Lightning's checkpoint callback saves at the end of a training epoch, after the
# module's epoch-end hook (the report), or, told so, at the end of validation, before it.
AT_VALIDATION_END = (
    "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
    "--trainer.callbacks.save_on_train_epoch_end=false",
)


@pytest.mark.parametrize("saved", [(), AT_VALIDATION_END], ids=["at_epoch_end", "before_report"])
def test_a_resume_does_not_report_the_diverged_trials_of_an_earlier_epoch(
    saved, tmp_path, monkeypatch, capsys
):
    """Epoch 0's first line-search trial diverges (the filter's forward patched to
    raise), and the fit stops after that epoch: it reports the trial once, its checkpoint
    holds the optimiser's count whether it was written before the report or after it, and
    the resumed fit reports nothing more (a checkpoint written before the report used to
    hold the count reported so far, 0, and the resumed fit reported epoch 0's trial again
    at epoch 1)."""
    first_trial_diverges(monkeypatch)
    fit(tmp_path / "a", 1, *saved)
    monkeypatch.undo()
    reports = [line for line in capsys.readouterr().out.splitlines() if "diverge" in line]
    assert reports == [
        "epoch 0: 1 line-search trial(s) made the filter diverge; the search stepped back from them"
    ]
    (ckpt_path,) = (tmp_path / "a").rglob("*.ckpt")
    ckpt = torch.load(ckpt_path, weights_only=False)
    assert ckpt["optimizer_states"][0]["state"][0]["diverged_trials"] == 1
    assert ckpt["torchekf_diverged_seen"] == 1
    resumed = fit(tmp_path / "b", EPOCHS, *saved, "--ckpt_path", str(ckpt_path))
    assert "diverge" not in capsys.readouterr().out
    assert len(resumed.model.history) == EPOCHS + 1
