"""LightningDataModule: simulated sequences, or the user's own recorded npz logs."""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from torchekf.io import load_data, load_params
from torchekf.sim import simulate_from_spec
from torchekf.spec import ConfigError

__all__ = ["EKFDataModule", "SequenceDataset"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}


class SequenceDataset(Dataset):
    """Sequences of a data dict (npz format); item b is every array's b-th sequence.

    ``dt`` is repeated per item so that a collated batch carries it.
    """

    def __init__(self, data: dict[str, torch.Tensor]) -> None:
        self.data = {k: v for k, v in data.items() if k != "dt"}
        self.dt = data["dt"]
        self.length = data["controls"].shape[0]

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = {k: v[index] for k, v in self.data.items()}
        item["dt"] = self.dt
        return item


def _split(data: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: (v if k == "dt" else v[index]) for k, v in data.items()}


class EKFDataModule(L.LightningDataModule):
    """Training and held-out sequences, simulated or read from npz files.

    Exactly one of ``simulation`` and ``path`` is given.

    Args:
        simulation: a simulation spec (see :func:`torchekf.sim.simulate_from_spec`); the
            held-out set is simulated with seed ``seed + 1`` and ``num_val_sequences``.
        path: an npz data file (see :mod:`torchekf.io`).
        val_path: held-out npz file; when absent, the last ``val_fraction`` of the
            sequences of ``path`` are held out.
        num_val_sequences: held-out sequences to simulate.
        val_fraction: fraction of ``path``'s sequences held out when no ``val_path``.
        batch_size: sequences per batch; None = all (full batch, as L-BFGS wants).
        dtype: ``float64`` (default) or ``float32``.
        reference_params: exported params YAML of a reference filter (e.g. your
            hand-tuned one, or the truth of a synthetic data set) shown beside the learned
            values and evaluated on the held-out set; with ``simulation`` the true filter
            is the reference.
    """

    def __init__(
        self,
        simulation: dict[str, Any] | None = None,
        path: str | None = None,
        val_path: str | None = None,
        num_val_sequences: int = 64,
        val_fraction: float = 0.2,
        batch_size: int | None = None,
        dtype: str = "float64",
        reference_params: str | None = None,
    ) -> None:
        super().__init__()
        if (simulation is None) == (path is None):
            raise ConfigError("EKFDataModule needs exactly one of 'simulation' and 'path'")
        if dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        if not 0 < val_fraction < 1:
            raise ConfigError(f"val_fraction must be in (0, 1), got {val_fraction}")
        if batch_size is not None and batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1 or null, got {batch_size}")
        self.save_hyperparameters()
        self.simulation = simulation
        self.path = path
        self.val_path = val_path
        self.num_val_sequences = int(num_val_sequences)
        self.val_fraction = float(val_fraction)
        self.batch_size = batch_size
        self.dtype = DTYPES[dtype]
        self.reference_params = reference_params
        self.true_filter = None
        self.train_data: dict[str, torch.Tensor] | None = None
        self.val_data: dict[str, torch.Tensor] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_data is not None:
            return
        previous = torch.get_default_dtype()
        torch.set_default_dtype(self.dtype)
        try:
            if self.simulation is not None:
                seed = int(self.simulation.get("seed", 0))
                self.train_data, self.true_filter = simulate_from_spec(self.simulation)
                self.val_data, _ = simulate_from_spec(
                    self.simulation, seed=seed + 1, num_sequences=self.num_val_sequences
                )
            else:
                data = load_data(self.path, dtype=self.dtype)
                if self.val_path is not None:
                    self.train_data, self.val_data = (
                        data,
                        load_data(self.val_path, dtype=self.dtype),
                    )
                else:
                    count = data["controls"].shape[0]
                    num_val = max(1, int(round(self.val_fraction * count)))
                    if num_val >= count:
                        raise ValueError(f"{self.path} has {count} sequences: too few to hold out")
                    index = torch.arange(count)
                    self.train_data = _split(data, index[: count - num_val])
                    self.val_data = _split(data, index[count - num_val :])
            if self.reference_params is not None:
                self.true_filter, _ = load_params(self.reference_params, dtype=self.dtype)
        finally:
            torch.set_default_dtype(previous)

    def _loader(self, data: dict[str, torch.Tensor]) -> DataLoader:
        dataset = SequenceDataset(data)
        size = self.batch_size or len(dataset)
        return DataLoader(dataset, batch_size=size, shuffle=False)

    def train_dataloader(self) -> DataLoader:
        trainer = getattr(self, "trainer", None)
        world = trainer.world_size if trainer is not None else 1
        if world > 1:
            # DDP: rank r filters sequences r, r + W, r + 2W, … (no sequence twice, none
            # left out, unlike a DistributedSampler that pads); the loss is all-reduced.
            count = self.train_data["controls"].shape[0]
            if count < world:
                raise ValueError(f"{count} training sequences cannot be shared by {world} ranks")
            index = torch.arange(count)[trainer.global_rank :: world]
            return self._loader(_split(self.train_data, index))
        return self._loader(self.train_data)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_data)
