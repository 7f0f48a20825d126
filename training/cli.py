"""``python -m training fit --config configs/<scenario>.yaml``: the LightningCLI entry point."""

from __future__ import annotations

from lightning.pytorch.cli import LightningCLI

from torchekf.memory import return_freed_memory
from training.data import EKFDataModule
from training.module import EKFLearner

__all__ = ["cli_main"]


def cli_main(args: list[str] | None = None, run: bool = True) -> LightningCLI:
    """Build (and by default run) the CLI; ``args`` lets tests drive it."""
    return_freed_memory()
    return LightningCLI(
        EKFLearner,
        EKFDataModule,
        args=args,
        run=run,
        seed_everything_default=0,
        save_config_kwargs={"overwrite": True},
    )
