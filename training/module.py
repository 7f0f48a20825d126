"""LightningModule that learns a filter's noise and calibration parameters."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import lightning as L
import torch

from torchekf.checks import check_filter_inputs
from torchekf.consistency import check_consistency, format_consistency
from torchekf.errors import FilterDivergenceError
from torchekf.exports import FORMATS as EXPORT_FORMATS
from torchekf.exports import export_files, export_params_staged
from torchekf.filter import ExtendedKalmanFilter, FilterResult, temporarily
from torchekf.fisher import format_errors
from torchekf.fisher import standard_errors as fisher_standard_errors
from torchekf.io import run_on_data
from torchekf.memory import return_freed_memory
from torchekf.optim import LBFGS, LINE_SEARCHES
from torchekf.plots import plot_convergence, plot_filter_run
from torchekf.report import (
    format_table,
    map_rmse,
    nis_ratio,
    parameter_entries,
    parameter_values,
    position_rmse,
)
from torchekf.slam import EKFSLAM, slam_version
from torchekf.spec import ConfigError, build_filter
from torchekf.unroll import collector_paused

__all__ = ["EKFLearner", "LOSSES"]

LOSSES = ("innovation_nll", "state_nll", "state_mse")
DTYPES = {"float64": torch.float64, "float32": torch.float32}


def run_filter(ekf: ExtendedKalmanFilter, batch: dict[str, torch.Tensor]) -> FilterResult:
    """Run ``ekf`` on a collated batch of the npz format, as training does (no
    innovations kept)."""
    return run_on_data(ekf, batch, return_innovations=False)


def filter_loss(
    ekf: ExtendedKalmanFilter, result: FilterResult, batch: dict[str, torch.Tensor], loss: str
) -> torch.Tensor:
    """The training loss, averaged per sequence and step.

    * ``innovation_nll``: −(1/BT) Σ log p(y_t | y_<t) — needs no ground truth.
    * ``state_nll``: (1/BT) Σ ½ (eᵀP⁻¹e + log det P + d log 2π), e = local(x̂, x).
    * ``state_mse``: (1/BT) Σ ‖e‖² (identifies only ratios of P₀, Q, R).

    Returns a float64 scalar for a filter of any dtype.
    """
    # Summed in float64 whatever the filter's dtype: a float32 sum of B·T terms has
    # round-off far above the differences L-BFGS's line search compares.
    steps = result.mean.shape[0] * result.mean.shape[1]
    if loss == "innovation_nll":
        return -result.log_likelihood.double().sum() / steps
    if "states" not in batch:
        raise ValueError(f"loss {loss!r} needs ground-truth 'states' in the data")
    err = ekf.motion.state_space.local(result.mean, batch["states"])
    if loss == "state_mse":
        return err.pow(2).sum(-1).double().sum() / steps
    chol = torch.linalg.cholesky(result.cov)
    white = torch.linalg.solve_triangular(chol, err[..., None], upper=False)[..., 0]
    logdet = 2 * torch.log(chol.diagonal(dim1=-2, dim2=-1)).sum(-1)
    d = err.shape[-1]
    per_step = white.pow(2).sum(-1) + logdet + d * math.log(2 * math.pi)
    return 0.5 * per_step.double().sum() / steps


class EKFLearner(L.LightningModule):
    """Learn Q, R and calibration of a filter by gradient descent through the EKF.

    Args:
        filter: the filter spec with the *initial* values (see :mod:`torchekf.spec`).
        loss: one of ``innovation_nll`` (default), ``state_nll``, ``state_mse``.
        optimizer: ``{name: lbfgs, lr, max_iter, history_size, tolerance_grad,
            tolerance_change, line_search}`` (full-batch L-BFGS, the default; the
            tolerances default to 1e-10 and 1e-14, which reach the exact optimum; a
            noisier loss such as EKF-SLAM's stops sooner with a larger
            ``tolerance_change``; ``line_search`` is ``strong_wolfe`` — torch's, the
            default in float64 — or ``approximate_wolfe``, which tolerates the loss's
            round-off, the default in float32: :mod:`torchekf.optim`) or
            ``{name: adam, lr}``.
        export_path: where the learned params (``.yaml`` + ``.safetensors``) are written
            at the end of fitting; None to skip.
        dtype: ``float64`` (default) or ``float32``.
        num_threads: torch intra-op threads for the run (None: torch's default). Use 1
            when several jobs share the cores: oversubscribed threads slow the filter's
            many small ops several-fold.
        export_formats: deployed formats written beside the params at the end of fitting
            (into ``<export dir>/exports/``): any of ``camera_info``, ``opencv``,
            ``robot_localization``, ``tum`` (the held-out sequences, filtered).
        plots: write PNGs at the end of fitting into ``<log dir>/plots/``: parameter
            convergence per epoch, and trajectory, NIS and innovations on the held-out set.
        standard_errors: report each learned value's standard error (observed Fisher
            information on the training data, :mod:`torchekf.fisher`).
        gate_from_epoch: the sensors' χ² outlier gates (``gate`` in the filter spec) act
            from this epoch on, or ``"converged"``: from the first epoch after the
            gate-free fit has converged (L-BFGS only; the fit then goes on until the gated
            fit converges, so give it the epochs). A gate judges with the current R and
            P: from far-off initial values it rejects clean blocks or keeps outliers (on
            the default camera scenario one gate-free epoch is not enough: with its
            half-learned values the gate rejects 99.8 % of the clean blocks and the fit
            stalls), so the gate-free fit first brings the parameters to the
            (outlier-inflated) optimum; then the gates act and L-BFGS restarts on the
            changed objective.
        standard_errors_chunk: sequences per double back-propagation of that Hessian
            (None: all at once, the fastest; a chunk bounds the memory, e.g. for SLAM).
        standard_errors_rows_per_pass: rows of that Hessian per second
            back-propagation (:func:`torchekf.fisher.nll_hessian`); default 1, the least
            memory. On the default camera scenario (10 parameters, 256 sequences) 5 rows
            take 10 s in 1.1 GB against 19 s in 0.7 GB for 1.
        consistency_level: level of the held-out χ² consistency check run before and
            after learning (:mod:`torchekf.consistency`).
        compile_training: run the training evaluations with the filter's compiled step
            (``torch.compile``, the filter's ``compile_step``): compiled once, on the first
            evaluation (about a minute on 2 cores with torch's compile cache cold,
            seconds with it warm), then each evaluation is several times faster. The
            validation passes and the end-of-fit report stay eager (one-off runs that a
            compilation would not pay for), and the exported filter is not changed. The
            known-map filter only.
    """

    def __init__(
        self,
        filter: dict[str, Any],
        loss: str = "innovation_nll",
        optimizer: dict[str, Any] | None = None,
        export_path: str | None = "learned_params.yaml",
        dtype: str = "float64",
        num_threads: int | None = None,
        export_formats: list[str] | None = None,
        plots: bool = True,
        standard_errors: bool = True,
        standard_errors_chunk: int | None = None,
        standard_errors_rows_per_pass: int = 1,
        gate_from_epoch: int | str = 0,
        consistency_level: float = 0.95,
        compile_training: bool = False,
    ) -> None:
        super().__init__()
        if num_threads is not None and num_threads < 1:
            raise ConfigError(f"num_threads must be >= 1 or null, got {num_threads}")
        unknown_formats = [f for f in export_formats or () if f not in EXPORT_FORMATS]
        if unknown_formats:
            raise ConfigError(
                f"model.export_formats has unknown format(s) {unknown_formats}; "
                f"the formats are {list(EXPORT_FORMATS)}"
            )
        if not 0.0 < consistency_level < 1.0:
            raise ConfigError(f"consistency_level must be in (0, 1), got {consistency_level}")
        if loss not in LOSSES:
            raise ConfigError(f"loss must be one of {LOSSES}, got {loss!r}")
        if dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.optimizer_spec = dict(optimizer or {"name": "lbfgs"})
        name = self.optimizer_spec.get("name", "lbfgs")
        allowed = {
            "lbfgs": {
                "name",
                "lr",
                "max_iter",
                "history_size",
                "tolerance_grad",
                "tolerance_change",
                "line_search",
            },
            "adam": {"name", "lr"},
        }
        if name not in allowed:
            raise ConfigError(f"optimizer.name must be 'lbfgs' or 'adam', got {name!r}")
        unknown = set(self.optimizer_spec) - allowed[name]
        if unknown:
            raise ConfigError(f"unknown key(s) {sorted(unknown)} in optimizer ({name})")
        line_search = self.optimizer_spec.get("line_search")
        if line_search is not None and line_search not in LINE_SEARCHES:
            raise ConfigError(
                f"optimizer.line_search must be one of {list(LINE_SEARCHES)} or null "
                f"(by dtype), got {line_search!r}"
            )
        self.save_hyperparameters()
        self.loss_name = loss
        self.export_path = export_path
        self.ekf = build_filter(filter, dtype=DTYPES[dtype])
        if not any(p.requires_grad for p in self.ekf.parameters()):
            raise ConfigError("the filter has no learnable parameter (all 'learnable: false')")
        self.initial_values = parameter_values(self.ekf, learnable_only=True)
        if compile_training and isinstance(self.ekf, EKFSLAM):
            raise ConfigError(
                "model.compile_training is for the known-map filter; EKF-SLAM's step runs "
                "uncompiled"
            )
        self.compile_training = bool(compile_training)
        self.num_threads = num_threads
        self.export_formats = list(export_formats or [])
        self.plots = bool(plots)
        self.standard_errors = bool(standard_errors)
        if standard_errors_chunk is not None and standard_errors_chunk < 1:
            raise ConfigError(
                f"standard_errors_chunk must be >= 1 or null, got {standard_errors_chunk}"
            )
        self.standard_errors_chunk = standard_errors_chunk
        if (
            isinstance(standard_errors_rows_per_pass, bool)
            or not isinstance(standard_errors_rows_per_pass, int)
            or standard_errors_rows_per_pass < 1
        ):
            raise ConfigError(
                "standard_errors_rows_per_pass must be an integer >= 1, got "
                f"{standard_errors_rows_per_pass!r}"
            )
        self.standard_errors_rows_per_pass = standard_errors_rows_per_pass
        if gate_from_epoch == "converged":
            if name != "lbfgs":
                raise ConfigError(
                    "gate_from_epoch: converged needs the lbfgs optimizer (its convergence "
                    "is an epoch that moves no parameter)"
                )
        elif isinstance(gate_from_epoch, bool) or not isinstance(gate_from_epoch, int):
            raise ConfigError(
                f"gate_from_epoch must be an integer >= 0 or 'converged', got {gate_from_epoch!r}"
            )
        elif gate_from_epoch < 0:
            raise ConfigError(f"gate_from_epoch must be >= 0, got {gate_from_epoch}")
        self.gate_from_epoch = gate_from_epoch
        # With gate_from_epoch "converged": the epoch from which the gates act (None: not yet).
        self._gates_from: int | None = None
        self.consistency_level = float(consistency_level)
        self.dt: float | None = None
        self.summary: dict[str, Any] = {}
        # Row 0: the initial values; row e + 1: the values after epoch e.
        self.history: list[dict[str, float]] = [dict(self.initial_values)]
        # The learnable parameters at the start of the last epoch (on_train_epoch_start).
        self._epoch_start: torch.Tensor | None = None
        # Diverged line-search trials already reported (torchekf.optim.LBFGS's count).
        self._diverged_seen = 0
        # Training evaluations (closure calls) within the current optimiser step.
        self._evaluations = 0

    def setup(self, stage: str) -> None:
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        if self.ekf.checkpoint_every is not None:
            # A checkpointed unroll is chosen to bound memory: keep the process's
            # resident memory to the tensors alive (see torchekf.memory for the cost).
            return_freed_memory()

    def on_fit_start(self) -> None:
        # Before any work: the data must fit the filter (shapes, dtype, device, values,
        # model outputs), not fail deep inside the first L-BFGS evaluation.
        dm = getattr(self.trainer, "datamodule", None)
        for label in ("train_data", "val_data"):
            data = getattr(dm, label, None)
            if data is None:
                continue
            data = _on(data, self.device)
            sensors = [k[5:] for k in data if k.startswith("meas_")]
            try:
                check_filter_inputs(
                    self.ekf,
                    data["controls"],
                    {n: data[f"meas_{n}"] for n in sensors},
                    data["initial_mean"],
                    data["initial_cov"],
                    {n: data[f"mask_{n}"] for n in sensors if f"mask_{n}" in data},
                    float(data["dt"]),
                )
            except ValueError as err:
                raise type(err)(f"{label.replace('_', ' ')}: {err}") from err

    def forward(self, batch: dict[str, torch.Tensor]) -> FilterResult:
        return run_filter(self.ekf, batch)

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        self._evaluations = 0  # an optimiser step starts: its first evaluation is next

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        self.dt = float(batch["dt"].reshape(-1)[0])
        self._evaluations += 1
        compiled = {"compile_step": True} if self.compile_training else {}
        diverged = None
        try:
            with temporarily(self.ekf, **compiled):
                result = self(batch)
        except FilterDivergenceError as err:
            if self.trainer.world_size == 1:
                raise  # torchekf.optim.LBFGS steps back from a diverged trial itself
            # Under DDP the other ranks wait in this evaluation's all-reduces: this rank
            # joins them with a loss of +∞ (_loss_of_all_ranks).
            diverged, loss = err, self._wall()
        else:
            loss = filter_loss(self.ekf, result, batch, self.loss_name)
        if self.trainer.world_size > 1:
            loss = self._loss_of_all_ranks(loss, batch["controls"].shape[0], diverged)
        self.log(
            "train_loss",
            loss,
            prog_bar=True,
            on_step=True,
            on_epoch=False,
            batch_size=batch["controls"].shape[0],
        )
        return loss

    def backward(self, loss: torch.Tensor, *args: Any, **kwargs: Any) -> None:
        # The backward pass through T steps runs T compiled (or many eager) backward
        # functions from Python, as the forward's time loop does: the same reason to
        # pause the cyclic collector (torchekf.unroll.collector_paused).
        with collector_paused():
            super().backward(loss, *args, **kwargs)

    def _wall(self) -> torch.Tensor:
        """A loss of +∞ whose gradient is 0 for every learnable parameter (each takes
        part in the backward pass, as DDP's gradient all-reduce needs)."""
        params = [p for p in self.ekf.parameters() if p.requires_grad]
        return torch.stack([p.sum() for p in params]).sum() * 0.0 + math.inf

    def _loss_of_all_ranks(
        self, loss: torch.Tensor, count: int, diverged: FilterDivergenceError | None = None
    ) -> torch.Tensor:
        """Several processes (DDP), each filtering its own shard of the training
        sequences (:class:`~training.data.EKFDataModule`): the loss of *all* sequences.

        With ℓ_r the mean loss of rank r's B_r sequences, the full-batch loss is
        L = Σ_r B_r ℓ_r / Σ_r B_r. L-BFGS's line search compares loss values, so every
        rank must see L itself (all-reduced), not its own ℓ_r, or the ranks' searches
        take different steps and their parameters drift apart. The returned tensor has
        the value L and the gradient of W · B_r ℓ_r / B (W ranks), which DDP's averaging
        of the gradients over the ranks turns into ∇L.

        Where some rank's filter diverged (``diverged``: this rank's error) or its loss is
        not finite, L is not finite on every rank alike. At a line-search trial of
        :class:`~torchekf.optim.LBFGS` every rank then returns the same wall, +∞, and
        every rank's search steps back from it, in step with the others. At the start of
        an optimiser step, or with another optimiser, there is nothing to step back to:
        every rank raises (the diverged rank its own error), none is left waiting in a
        collective.
        """
        parts = torch.stack([loss.detach() * count, loss.new_tensor(float(count))])
        total = self.trainer.strategy.reduce(parts, reduce_op="sum")
        if not math.isfinite(float(total[0])):
            return self._diverged_on_some_rank(diverged)
        sequences = int(total[1])
        expected = getattr(getattr(self.trainer, "datamodule", None), "train_data", None)
        if expected is not None and sequences != expected["controls"].shape[0]:
            raise RuntimeError(
                f"the {self.trainer.world_size} ranks filtered {sequences} training "
                f"sequences in all, the data hold {expected['controls'].shape[0]}: each rank "
                "must get its own shard (EKFDataModule shards; Trainer(use_distributed_sampler="
                "False), the default of `python -m training`, keeps Lightning from sharding again)"
            )
        scaled = loss * (self.trainer.world_size * count / sequences)
        return scaled + (total[0] / sequences - scaled).detach()

    def _diverged_on_some_rank(self, diverged: FilterDivergenceError | None) -> torch.Tensor:
        """The wall (:meth:`_wall`) where the optimiser steps back from it, else the
        error (:meth:`_loss_of_all_ranks`)."""
        inner = self._torch_optimizer()
        steps_back = (
            isinstance(inner, LBFGS) and inner.line_search_fn is not None and self._evaluations > 1
        )
        if steps_back:
            return self._wall()
        if diverged is not None:
            raise diverged
        where = "the start of an optimiser step" if self._evaluations == 1 else "this evaluation"
        raise RuntimeError(
            f"rank {self.global_rank}: the training loss of all {self.trainer.world_size} ranks "
            f"is not finite at {where}: a rank's filter diverged (that rank's own error "
            "names the step, sensor and sequences) or its loss is not finite, and there is "
            "no point to step back to"
        )

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        diverged = None
        try:
            # Eager: a compiled step pays off over the fit's many training evaluations,
            # not for one pass an epoch at another batch size without gradients (a new
            # compile).
            with temporarily(self.ekf, compile_step=False):
                result = self(batch)
        except FilterDivergenceError as err:
            if self.trainer.world_size == 1:
                raise
            diverged = err
        if self.trainer.world_size > 1:
            self._raise_where_a_rank_diverged(diverged)
        size = batch["controls"].shape[0]
        self.log(
            "val_nll",
            filter_loss(self.ekf, result, batch, "innovation_nll"),
            prog_bar=True,
            batch_size=size,
            sync_dist=True,
        )
        self.log("val_nis_ratio", nis_ratio(result), batch_size=size, sync_dist=True)
        if "states" in batch:
            self.log(
                "val_rmse",
                position_rmse(self.ekf, result, batch["states"]),
                prog_bar=True,
                batch_size=size,
                sync_dist=True,
            )

    def _raise_where_a_rank_diverged(self, diverged: FilterDivergenceError | None) -> None:
        """Several processes (DDP): the held-out filter of some rank diverged
        (``diverged``: this rank's error). The metrics' all-reduces that follow would
        leave the other ranks waiting for it, so every rank learns of it first (one
        all-reduce of the ranks' diverged flags) and every rank raises: the diverged
        ones their own error (it names the step, sensor and sequences), the others one
        that says which ranks' filters diverged."""
        flags = torch.zeros(self.trainer.world_size, dtype=torch.float64, device=self.device)
        flags[self.global_rank] = float(diverged is not None)
        flags = self.trainer.strategy.reduce(flags, reduce_op="sum")
        ranks = [r for r, flag in enumerate(flags.tolist()) if flag > 0]
        if diverged is not None:
            raise diverged
        if ranks:
            raise RuntimeError(
                f"rank {self.global_rank}: the held-out filter diverged on rank(s) "
                f"{', '.join(map(str, ranks))} of {self.trainer.world_size} (their own error "
                "names the step, sensor and sequences); validation stops on every rank"
            )

    def on_train_epoch_start(self) -> None:
        """Full-batch L-BFGS: an epoch that left every parameter unchanged (by 1e-6) made
        no progress — its line searches found no decrease — and so would every later
        one: the fit has converged and stops instead of spending more epochs."""
        inner = self._torch_optimizer()
        if self.gate_from_epoch == "converged":
            self.ekf.gating = self._gates_from is not None
        else:
            self.ekf.gating = self.current_epoch >= self.gate_from_epoch
            if self.ekf.gates and 0 < self.gate_from_epoch == self.current_epoch:
                # The gates start: a new objective, no curvature or progress carries over.
                inner.state.clear()
                self._epoch_start = None
        if not isinstance(inner, torch.optim.LBFGS):
            return
        now = torch.cat([p.detach().flatten() for p in self.ekf.parameters() if p.requires_grad])
        if self._epoch_start is not None and self._epoch_start.shape == now.shape:
            # The raw parameters are dimensionless and O(1) (torchekf.parameters): 1e-6 is
            # a relative change of 1e-6 of a σ or a focal length, 1e-4 px of a principal
            # point — far below anything the data determine.
            if (now - self._epoch_start.to(now)).abs().max().item() <= 1e-6:
                if self.ekf.gates and self.gate_from_epoch == "converged" and not self.ekf.gating:
                    self._gates_from = self.current_epoch
                    self.ekf.gating = True
                    inner.state.clear()
                    self._epoch_start = now.clone()
                    self.print(
                        f"epoch {self.current_epoch}: converged without the gates; "
                        "the gates act from here"
                    )
                    return
                self.print(f"epoch {self.current_epoch}: converged (no parameter moved)")
                self.trainer.should_stop = True
                return
        self._epoch_start = now.clone()

    def _record_epoch(self) -> None:
        """Append the current values as epoch ``current_epoch``'s row (once)."""
        if len(self.history) < self.current_epoch + 2:
            self.history.append(parameter_values(self.ekf, learnable_only=True))

    def on_train_epoch_end(self) -> None:
        if self.trainer.should_stop and len(self.history) == self.current_epoch + 1:
            return  # stopped at the start of this epoch (converged): no step was taken
        self._record_epoch()
        values = self.history[-1]
        self.log_dict({k: float(v) for k, v in values.items()}, batch_size=1)
        shown = ", ".join(f"{k}={v:.5g}" for k, v in values.items())
        self.print(f"epoch {self.current_epoch}: {shown}")
        self._report_diverged_trials()

    def _torch_optimizer(self) -> torch.optim.Optimizer:
        """The torch optimiser inside Lightning's wrapper."""
        optimizer = self.optimizers()
        return getattr(optimizer, "optimizer", optimizer)

    def _diverged_trials(self) -> int:
        """The optimiser's count of diverged line-search trials (torchekf.optim.LBFGS; 0
        for the others)."""
        inner = self._torch_optimizer()
        params = getattr(inner, "_params", None)
        return inner.state.get(params[0], {}).get("diverged_trials", 0) if params else 0

    def _report_diverged_trials(self) -> None:
        """Print how many of the epoch's line-search trials made the filter diverge (the
        line search steps back from them, :mod:`torchekf.optim`)."""
        count = self._diverged_trials()
        if count < self._diverged_seen:
            self._diverged_seen = 0  # the optimiser's state was cleared (the gates started)
        if count > self._diverged_seen:
            self.print(
                f"epoch {self.current_epoch}: {count - self._diverged_seen} line-search "
                "trial(s) made the filter diverge; the search stepped back from them"
            )
        self._diverged_seen = count

    def configure_optimizers(self) -> torch.optim.Optimizer:
        spec = self.optimizer_spec
        params = [p for p in self.ekf.parameters() if p.requires_grad]
        if spec.get("name", "lbfgs") == "adam":
            return torch.optim.Adam(params, lr=float(spec.get("lr", 0.05)))
        # float32 round-off in the loss hides the last decreases from the strong-Wolfe
        # test of loss values (torchekf.optim); float64 keeps torch's search unchanged.
        default = "approximate_wolfe" if self.hparams.dtype == "float32" else "strong_wolfe"
        return LBFGS(
            params,
            lr=float(spec.get("lr", 1.0)),
            max_iter=int(spec.get("max_iter", 20)),
            history_size=int(spec.get("history_size", 20)),
            line_search_fn=spec.get("line_search") or default,
            tolerance_grad=float(spec.get("tolerance_grad", 1e-10)),
            tolerance_change=float(spec.get("tolerance_change", 1e-14)),
        )

    @torch.no_grad()
    def evaluate(
        self,
        ekf: ExtendedKalmanFilter,
        data: dict[str, torch.Tensor],
        true_map: torch.Tensor | None = None,
    ) -> dict[str, float]:
        """Held-out metrics of ``ekf``: innovation NLL, NIS ratio, position RMSE, and for
        EKF-SLAM with the true map known the map RMSE after the last step."""
        batch = {k: v.to(self.device) for k, v in data.items()}
        result = run_filter(ekf, batch)
        out = {
            "nll": filter_loss(ekf, result, batch, "innovation_nll").item(),
            "nis_ratio": nis_ratio(result),
        }
        if "states" in batch:
            out["position_rmse"] = position_rmse(ekf, result, batch["states"])
        if true_map is not None:
            out["map_rmse"] = map_rmse(result, true_map)
        for name, gated in result.gated.items():
            # The share of the measured blocks beyond the χ² gate (rejected or down-weighted).
            measured = gated | result.masks[name]
            out[f"gated_{name}"] = (gated.sum() / measured.sum().clamp_min(1)).item()
        return out

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # `torchekf export` needs the step length the parameters belong to.
        checkpoint["torchekf_dt"] = self.dt
        # Checkpoints are written at the end of validation, before on_train_epoch_end:
        # the epoch's optimizer step is done, so its row of the history is known.
        self._record_epoch()
        checkpoint["torchekf_history"] = self.history
        checkpoint["torchekf_epoch_start"] = self._epoch_start
        checkpoint["torchekf_gates_from"] = self._gates_from
        # The optimiser's count, not the count reported so far: the trials are in the
        # saved optimiser state, and this epoch's report (on_train_epoch_end) may come
        # after this (a checkpoint at validation's end) or before it (Lightning's default,
        # at the training epoch's end); either way a resume must not report them again.
        checkpoint["torchekf_diverged_seen"] = self._diverged_trials()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.dt = checkpoint.get("torchekf_dt")
        self.history = list(checkpoint.get("torchekf_history", self.history))
        self._epoch_start = checkpoint.get("torchekf_epoch_start")
        self._gates_from = checkpoint.get("torchekf_gates_from")
        self._diverged_seen = checkpoint.get("torchekf_diverged_seen", 0)

    def on_fit_end(self) -> None:
        # Trainer.log_dir is a collective under DDP: every rank asks, then only rank 0
        # reports and exports (every rank holds the same values).
        log_dir = Path(self.trainer.log_dir or self.trainer.default_root_dir)
        if self.trainer.global_rank != 0:
            return
        # The report's filter runs are one-off: eager, as the validation's.
        with temporarily(self.ekf, compile_step=False):
            self._report(log_dir)

    def _report(self, log_dir: Path) -> None:
        """The end-of-fit report (table, held-out metrics, consistency, standard
        errors, plots) and the exports, written under ``log_dir``."""
        if self.ekf.gates and self.gate_from_epoch == "converged" and self._gates_from is None:
            self.print(
                "gate_from_epoch: converged, but the gate-free fit did not converge within "
                "trainer.max_epochs: the gates never acted"
            )
        dm = getattr(self.trainer, "datamodule", None)
        true_filter = getattr(dm, "true_filter", None)
        true_map = None
        if isinstance(self.ekf, EKFSLAM) and true_filter is not None:
            if not isinstance(true_filter, EKFSLAM):
                # The simulator's filter knows the map; compare with it mapping too.
                true_filter, true_map = slam_version(true_filter, self.ekf)
        true_values = parameter_values(true_filter) if true_filter is not None else None
        learned = parameter_values(self.ekf, learnable_only=True)
        self.summary = {"learned": learned, "initial": self.initial_values, "true": true_values}
        units = {k: (unit, rel) for k, (_, unit, rel) in parameter_entries(self.ekf).items()}
        lines = ["", format_table(learned, self.initial_values, true_values, units)]
        val = getattr(dm, "val_data", None)
        if val is not None:
            metrics = self.evaluate(self.ekf, val, true_map)
            self.summary["held_out"] = metrics
            lines.append(
                "held-out (learned): " + ", ".join(f"{k}={v:.6g}" for k, v in metrics.items())
            )
            if true_filter is not None:
                ref = self.evaluate(true_filter.to(self.device), val, true_map)
                self.summary["held_out_true_params"] = ref
                lines.append(
                    "held-out (true)   : " + ", ".join(f"{k}={v:.6g}" for k, v in ref.items())
                )
                if "position_rmse" in metrics:
                    ratio = metrics["position_rmse"] / ref["position_rmse"] - 1
                    lines.append(f"position RMSE, learned vs true parameters: {100 * ratio:+.2f} %")
        if val is not None:
            lines += self._consistency(val, true_filter)
        train = getattr(dm, "train_data", None)
        if self.standard_errors and train is not None:
            errors = fisher_standard_errors(
                self.ekf,
                _on(train, self.device),
                chunk=self.standard_errors_chunk,
                rows_per_pass=self.standard_errors_rows_per_pass,
            )
            self.summary["standard_errors"] = errors.errors
            self.summary["identifiable"] = errors.identifiable
            lines += ["", "standard errors (training data):", format_errors(errors)]
        if self.plots:
            lines.append(self._plots(val, true_values, log_dir / "plots"))
        if self.export_path and self.dt is not None:
            info = {k: v for k, v in self.summary.items() if k.startswith("held_out")}
            paths = export_params_staged(self.ekf, self.export_path, self.dt, extra=info or None)
            lines.append(f"exported {paths[0]} and {paths[1]}")
            if self.export_formats:
                out_dir = Path(self.export_path).parent / "exports"
                written = export_files(self.ekf, self.export_formats, out_dir, self.dt, val)
                lines.append(f"exported {', '.join(self.export_formats)} to {out_dir}/")
                self.summary["exports"] = [str(p) for p in written]
        self.print("\n".join(lines))

    def _consistency(self, val: dict[str, torch.Tensor], true_filter) -> list[str]:
        """The held-out χ² check with the initial and the learned values (and the truth)."""
        val = _on(val, self.device)
        initial = build_filter(self.hparams.filter, dtype=DTYPES[self.hparams.dtype])
        lines = [""]
        filters = [("initial", initial.to(self.device)), ("learned", self.ekf)]
        if true_filter is not None:
            filters.append(("true", true_filter.to(self.device)))
        self.summary["consistency"] = {}
        for label, ekf in filters:
            report = check_consistency(ekf, val, self.consistency_level)
            self.summary["consistency"][label] = report
            lines.append(format_consistency(report, f"held-out consistency, {label} values"))
        return lines

    def _plots(self, val: dict[str, torch.Tensor] | None, true_values, root: Path) -> str:
        paths = [plot_convergence(self.history, root / "convergence.png", true_values)]
        if val is not None:
            report = self.summary.get("consistency", {}).get("learned")
            paths += plot_filter_run(self.ekf, _on(val, self.device), root, report=report)
        self.summary["plots"] = [str(p) for p in paths]
        return f"plots: {', '.join(p.name for p in paths)} in {root}/"


def _on(data: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in data.items()}
