"""Exact resume: a fit stopped after any epoch and resumed with ``--ckpt_path`` ends at
the same parameters as the uninterrupted fit (L-BFGS history included)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import quiet_fit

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
