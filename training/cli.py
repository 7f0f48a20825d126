"""``python -m training fit --config configs/<scenario>.yaml``: the LightningCLI entry point.

Logging: unless a config sets ``trainer.logger``, every run logs to a
:class:`~lightning.pytorch.loggers.CSVLogger` (``<default_root_dir>/csv/version_N/
metrics.csv``: per-epoch parameter values, ``train_loss``, held-out ``val_nll``,
``val_nis_ratio``, ``val_rmse``) and, when TensorBoard (``tensorboard`` or
``tensorboardX``) is installed, to a :class:`~lightning.pytorch.loggers.TensorBoardLogger`
beside it (``<default_root_dir>/tensorboard/``). ``trainer.logger: false`` turns both off.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

from lightning.pytorch.cli import LightningCLI

from training.data import EKFDataModule
from training.module import EKFLearner

__all__ = ["cli_main", "default_loggers"]


def default_loggers(root_dir: str) -> list[Any]:
    """CSV always, TensorBoard when one of its writers is installed (see module docstring)."""
    from importlib.util import find_spec

    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    loggers: list[Any] = [CSVLogger(root_dir, name="csv")]
    if find_spec("tensorboard") or find_spec("tensorboardX"):
        # default_hp_metric off: no placeholder hp_metric = -1 series.
        loggers.append(TensorBoardLogger(root_dir, name="tensorboard", default_hp_metric=False))
    return loggers


class _NoTips(logging.Filter):
    """Drops Lightning's advertising tips (cloud services); keeps every other message."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("💡 Tip")


def _quiet_third_party_deprecations() -> None:
    """Silence deprecations raised inside Lightning's own code (its use of torch's
    ``LeafSpec`` and of jsonargparse's old API): a user cannot act on them, and they
    would bury the run's own output."""
    warnings.filterwarnings(
        "ignore",
        message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
        module=r"lightning\.pytorch\.utilities\._pytree",
    )
    warnings.filterwarnings(
        "ignore", category=DeprecationWarning, module=r"lightning\.pytorch\.cli"
    )


class _EKFCLI(LightningCLI):
    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list[Any]):
        if config.get("logger") in (None, True):
            config = {**config, "logger": default_loggers(config.get("default_root_dir") or ".")}
        return super()._instantiate_trainer(config, callbacks)


def cli_main(args: list[str] | None = None, run: bool = True) -> LightningCLI:
    """Build (and by default run) the CLI; ``args`` lets tests drive it."""
    _quiet_third_party_deprecations()
    rank_zero = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not any(isinstance(f, _NoTips) for f in rank_zero.filters):
        rank_zero.addFilter(_NoTips())
    return _EKFCLI(
        EKFLearner,
        EKFDataModule,
        args=args,
        run=run,
        seed_everything_default=0,
        save_config_kwargs={"overwrite": True},
        # The data module shards the sequences over DDP ranks itself (exactly, no padding).
        trainer_defaults={"use_distributed_sampler": False},
    )
