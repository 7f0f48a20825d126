"""The batched, differentiable extended Kalman filter.

Functional core: :func:`predict` and :func:`update` are pure functions of tensors.
:class:`ExtendedKalmanFilter` holds the models and the noise modules (never the belief
of a run) and unrolls predict/update over a batch of sequences ``(B, T)``.

Time convention: the initial belief (``initial_mean``, ``initial_cov``) is at step −1;
for t = 0..T−1 the filter predicts with ``controls[:, t]`` and then updates with the
measurements at t.

The update is the *square-root information form*. With P = L_P L_Pᵀ, R = L_R L_Rᵀ and the
K measurement blocks of one sensor whitened as G_i = L_R⁻¹ H_i L_P, ỹ_i = L_R⁻¹ y_i:

    A   = I + Σ_i m_i G_iᵀ G_i = C Cᵀ            (d × d, A ⪰ I: well conditioned)
    P⁺  = L_P A⁻¹ L_Pᵀ = W Wᵀ,  W = L_P C⁻ᵀ       (symmetric PSD by construction)
    δ   = P⁺ Σ_i m_i H_iᵀ R⁻¹ y_i = L_P C⁻ᵀ c,  c = C⁻¹ Σ_i m_i G_iᵀ ỹ_i
    x⁺  = x ⊕ δ

This is the exact joint update with S = H P Hᵀ + blockdiag(R) (K·m × K·m) but factors
only d × d and m × m matrices. Its log-likelihood is exact too (matrix determinant
lemma and Woodbury):

    log det S = Σ_i m_i log det R + log det A,     yᵀ S⁻¹ y = Σ_i m_i ‖ỹ_i‖² − ‖c‖²
    log p(y)  = −½ (yᵀ S⁻¹ y + log det S + M log 2π),  M = m · Σ_i m_i.

When the measured scalars of a step are fewer than the state's tangent dimension
(M = K'·m < d: an IMU or a GPS on a 21-dimensional state) :func:`update` uses the
*covariance form* instead, which factors only the M × M innovation covariance:

    S = H P Hᵀ + blockdiag(R) = L_S L_Sᵀ,   K = P Hᵀ S⁻¹,   δ = K y,
    P⁺ = (I − K H) P (I − K H)ᵀ + K blockdiag(R) Kᵀ      (Joseph form: PSD for PSD P)
    log p(y) = −½ (‖L_S⁻¹ y‖² + log det S + M log 2π).

The two forms are the same update (tests check it to 1e-10, values and gradients). The
switch at K'·m = d is a rule of thumb: the covariance form factors an M × M matrix, the
information form a d × d one, and both do O(d³) products; it was measured only at
M = 3, 6 with d = 21 (``benchmarks/bench_update_forms.py``). ``update(form=...)`` forces one.

Masked measurements (missing, NaN, out of view, behind the camera) enter with m_i = 0
(H_i = 0, y_i = 0, and their log det R is removed from log det S); shapes stay fixed and
nothing becomes NaN. Residuals go through the measurement space's ``local`` (angles wrap).
"""

from __future__ import annotations

import itertools
import logging
import math
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from torchekf import small_linalg
from torchekf.chi2 import chi2_quantile
from torchekf.errors import FilterDivergenceError
from torchekf.models.base import MotionModel, ObservationModel, gather_blocks
from torchekf.noise import Covariance
from torchekf.small_linalg import matmul as mm
from torchekf.unroll import collector_paused, scan

__all__ = [
    "UpdateResult",
    "FilterResult",
    "predict",
    "update",
    "ExtendedKalmanFilter",
    "block_mahalanobis",
    "check_dt",
    "cholesky_with_jitter",
    "apply_gate",
    "huber_root_weight",
    "leave_one_out_mahalanobis",
    "removed_logdet",
    "symmetrize",
    "trimmed_log_likelihood",
    "temporarily",
    "measured_triples",
    "measured_rows",
    "SensorSchedule",
    "scatter_rows",
    "used_blocks",
    "GATE_MODES",
    "GATE_STATISTICS",
]

GATE_MODES = ("reject", "huber")
GATE_STATISTICS = ("predicted", "leave_one_out")

# The compiled step's inductor options. A step costs much of its time in the generated
# Python wrapper's per-call work, one allocation per intermediate buffer and a size check
# per input: pointwise concatenation fuses the stacks that the entry-by-entry
# small-matrix code builds into the kernel's loops instead of writing each into a buffer
# of its own (B = 1 on the default camera scenario: 39 buffers instead of ≈ 150, 87 µs
# per step instead of 149; the default training step, B = 256: 0.26 s instead of 0.29
# s; B = 4096 forward 457 against 481 ms per run of 100 steps, forward+backward 809
# against 903 ms, B = 1024 and 16 384 the same or faster, min of 4–20 alternating in one
# process), and the size checks repeat what torch.compile's guards already checked.
# Scalar C++ (``cpp.simdlen`` 1: no SIMD): the step's loops gather packed rows by index
# and run d, m ≤ 8 small-matrix algebra entry by entry, which inductor's vectorised code
# does no faster (2-core AVX2 machine: forward B = 1, 64, 1024, 4096 the same or up to
# 6 % faster without, forward+backward B = 4096 1.5× faster, float32 forward B = 4096
# 1.3×) and compiles in a third less time (the default training step: 26 s instead of
# 37 s). Not ``cpp.vec_isa_ok`` False, which would spare inductor's SIMD probe (≈ 5 s
# once per compile cache, 0.8 s per process): inductor caches the probe's answers per
# process, and answered under it they stay "no SIMD" for every later compilation — the
# user's own models lose SIMD (AVX-512 for good), and kernels loaded from the compile
# cache that another process built with AVX-512 compute wrong values (seen: ``x + δ``
# on 40 float64 numbers wrote 8 of them).
COMPILE_OPTIONS: dict[str, object] = {
    "force_pointwise_cat": True,
    "size_asserts": False,
    "cpp.simdlen": 1,
}

# The torch.compile backend of the compiled step, read when a filter first builds it.
# "inductor" generates the fused kernel (C++ here, Triton on a GPU): the speed of
# compile_step. "aot_eager" captures and traces the same graphs (dynamo, AOTAutograd) and
# runs them with eager kernels, without code generation: to tell whether a difference
# comes from inductor, and for tests of the capture itself (graph counts, compile limits,
# recompilations), whose compilations take seconds instead of tens of seconds.
COMPILE_BACKEND = "inductor"
COMPILE_BACKENDS = ("inductor", "aot_eager")

# A compiled run whose steps measure at most FIXED_ROWS[-1] blocks (over all its
# sequences) pads every packed step to the first of these sizes that holds them, instead
# of marking the row count N dynamic: such a step costs the call, not its rows, and a
# dynamic N costs marks on every step's input and output rows, symbolic size guards and
# size arithmetic in every call (B = 1 forward 1.5× faster with a fixed N), for at most
# three compilations. Larger runs keep a dynamic N (padding to a fixed size would add
# rows' work: B = 256 forward 10–16 % slower).
FIXED_ROWS = (8, 16, 32)

# How many compilations of the filter's step one process keeps. torch.compile keeps them
# per code object — one for every filter instance, configuration, batch size, dtype and
# grad mode — and past its own limit (8) runs the step uncompiled with no more than a log
# line; three scenarios, each in float32 and float64, trained and then filtered without
# gradients, are 12.
COMPILE_LIMIT = 64


class _DropRecompileLimitLog(logging.Filter):
    """Drops dynamo's log line on a hit recompile limit: the filter warns itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "recompile_limit" not in record.getMessage()


_DYNAMO_LOG = logging.getLogger("torch._dynamo.convert_frame")


@contextmanager
def compile_settings() -> Iterator[None]:
    """torch.compile's settings for the compiled step, within a run of steps.

    - ``COMPILE_LIMIT`` compilations of the step instead of dynamo's 8, and a hit limit
      raised (the step warns and runs uncompiled) instead of logged.
    - Static shapes (what ``torch.compile(dynamic=False)`` sets, but patched around
      every call of the compiled step, ≈ 5 % of a B = 1 step): each batch size its own
      compilation, a dynamic size only where marked (the packed rows of large runs).
    - No duck sizing: with it, sizes and storage offsets that happen to be equal at the
      first compilation become guards. A packed step's rows are views into the run's
      rows, at an offset that a dynamic row count makes symbolic, and the first compiled
      step's offset (1) equalled a stride: every later step compiled a second graph
      (the cold warm-up twice as long), whose code also ran slower (B = 4096 forward:
      645 ms instead of 541 ms per run of 100 steps).
    """
    # Imported here: torch.compile has loaded them already, a plain filter need not.
    import torch._dynamo
    import torch.fx.experimental._config

    drop = _DropRecompileLimitLog()
    _DYNAMO_LOG.addFilter(drop)
    try:
        with (
            torch._dynamo.config.patch(
                recompile_limit=COMPILE_LIMIT,
                fail_on_recompile_limit_hit=True,
                automatic_dynamic_shapes=False,
                assume_static_by_default=True,
            ),
            torch.fx.experimental._config.patch(use_duck_shape=False),
        ):
            yield
    finally:
        _DYNAMO_LOG.removeFilter(drop)


def symmetrize(mat: Tensor) -> Tensor:
    """(A + Aᵀ)/2 over the last two dimensions. Args: mat ``(*B, d, d)``."""
    # In place on the fresh sum: one (d × d) buffer per call, not two.
    return (mat + mat.mT).mul_(0.5)


def cholesky_with_jitter(mat: Tensor, name: str, checked: bool = True) -> Tensor:
    """Cholesky factor of ``mat`` ``(*B, d, d)``; on failure retry with a jitter of
    1e-12·trace/d (float64) or 1e-6·trace/d (lower precision), which only matters once
    P has lost definiteness; if that fails too, raise :class:`FilterDivergenceError`
    naming ``name`` and the failed batch indices (the unroll adds the step). A factor
    with an inf/NaN diagonal (an overflowed ``mat``) counts as a failure. With
    ``checked=False`` (the lean step) nothing is read back to the host: the factor of a
    failed matrix is NaN, without a retry."""
    chol, failed = small_linalg.cholesky_ex(mat)
    if not checked:
        return torch.where(failed[..., None, None], torch.nan, chol)
    if bool(failed.any()):
        eps = 1e-12 if mat.dtype == torch.float64 else 1e-6
        d = mat.shape[-1]
        scale = mat.diagonal(dim1=-2, dim2=-1).abs().sum(-1).clamp_min(1e-30) / d
        eye = torch.eye(d, dtype=mat.dtype, device=mat.device)
        chol, failed = small_linalg.cholesky_ex(mat + eps * scale[..., None, None] * eye)
        if bool(failed.any()):
            bad = failed.reshape(failed.shape[0], -1).any(-1) if failed.dim() else failed[None]
            raise FilterDivergenceError(
                name,
                bad.nonzero()[:, 0].tolist(),
                bad.shape[0],
                not bool(torch.isfinite(mat[bad] if failed.dim() else mat).all()),
            )
    return chol


def predict(
    mean: Tensor,
    cov: Tensor,
    motion: MotionModel,
    process_cov: Tensor,
    control: Tensor,
    dt: float,
) -> tuple[Tensor, Tensor]:
    """EKF prediction: x⁻ = f(x, u),  P⁻ = F P Fᵀ + Q.

    Args:
        mean: ``(B, n)``.
        cov: ``(B, d, d)``.
        motion: the motion model.
        process_cov: Q in the tangent space at x⁻, ``(d, d)`` or ``(B, d, d)``.
        control: ``(B, du)``.
        dt: step length τ > 0.

    Returns:
        ``(mean (B, n), cov (B, d, d))``.
    """
    n, d = motion.state_space.dim, motion.state_space.tangent_dim
    _check_shape("mean", mean, (mean.shape[0], n), "B, n")
    _check_shape("cov", cov, (mean.shape[0], d, d), "B, d, d")
    nxt, jac = motion.jacobian(mean, control, dt)
    nxt = motion.state_space.normalize(nxt)
    return nxt, symmetrize(mm(mm(jac, cov), jac.mT) + process_cov)


@dataclass
class UpdateResult:
    """Outputs of one :func:`update` of one sensor.

    Attributes:
        mean: x⁺ ``(B, n)``.
        cov: P⁺ ``(B, d, d)``.
        log_likelihood: log p(y) of the used measurements ``(B,)`` (0 where none).
        nis: normalised innovation squared yᵀS⁻¹y ``(B,)``.
        count: number of measurement *scalars* used ``(B,)`` (the expected NIS).
        innovation: y_i = local(h(x⁻), z_i) ``(B, K, m)``; 0 where masked.
        innovation_cov: per-block S_i = H_i P⁻ H_iᵀ + R ``(B, K, m, m)`` (0 where unused) or None.
        used: the mask that was applied ``(B, K)``.
        gated: measured blocks beyond the χ² gate ``(B, K)``: rejected (mode "reject") or
            down-weighted and still used (mode "huber").

    With :func:`update`'s ``by_row``, ``innovation``, ``innovation_cov``, ``used`` and
    ``gated`` are rows ``(N, 1, …)``, one per row of its ``blocks``.
    """

    mean: Tensor
    cov: Tensor
    log_likelihood: Tensor
    nis: Tensor
    count: Tensor
    innovation: Tensor
    innovation_cov: Tensor | None
    used: Tensor
    gated: Tensor


def update(
    mean: Tensor,
    cov: Tensor,
    model: ObservationModel,
    noise_chol: Tensor,
    measurement: Tensor,
    mask: Tensor | None = None,
    *,
    return_innovation_cov: bool = True,
    compact: bool = True,
    form: str = "auto",
    gate_threshold: float | None = None,
    gate_mode: str = "reject",
    gate_statistic: str = "predicted",
    num_kept: int | None = None,
    blocks: Tensor | None = None,
    live: Tensor | None = None,
    block_measurements: Tensor | None = None,
    by_row: bool = False,
    slots: Tensor | None = None,
    checked: bool = True,
) -> UpdateResult:
    """Joint EKF update with K independent measurement blocks (information or covariance form).

    See the module docstring for the equations. With ``gate_threshold`` γ, a measured
    block whose squared Mahalanobis distance d_i² = y_iᵀ S_i⁻¹ y_i (S_i = H_i P⁻ H_iᵀ + R,
    the block's own innovation covariance) exceeds γ is an outlier: it is masked like a
    missing measurement and reported in ``gated``; the log-likelihood charges it the term
    of a block at the gate, −½ (γ + log det S_i + m log 2π)
    (:func:`trimmed_log_likelihood`), so that rejecting never pays. The decision is taken
    on detached values (it is not differentiable; mean and covariance are those of the
    update with those blocks left out, the gradient that of the trimmed likelihood).

    With ``gate_mode="huber"`` such a block is kept but down-weighted by Huber's weight
    w_i = min(1, √γ / d_i): its noise is inflated, R → R / w_i, so that its pull on the
    state grows like d_i instead of d_i² (bounded influence), and its log-likelihood term
    −½ (yᵀ S̃⁻¹ y + log det S̃) uses that S̃ (for large d_i the quadratic term grows
    linearly in d_i, as Huber's loss). It is reported in ``gated`` too. w_i is taken on
    detached values, as in iteratively reweighted least squares: the gradient is that of
    the likelihood with the R_i / w_i held fixed. ``innovation`` and ``innovation_cov``
    stay those of the model (S_i with R); ``nis`` and ``log_likelihood`` are the
    down-weighted ones.

    Args:
        mean: x⁻ ``(B, n)``.
        cov: P⁻ ``(B, d, d)``.
        model: the observation model (K blocks of size m).
        noise_chol: L_R, lower Cholesky factor of the per-block R, ``(m, m)``.
        measurement: z ``(B, K, m)``; non-finite entries count as missing.
        mask: bool ``(B, K)``, true where a measurement is present; None = all present.
        return_innovation_cov: also return the per-block S_i (costs a little).
        compact: evaluate the model only at the measured blocks (exact: unmeasured
            blocks contribute nothing); False evaluates all K.
        form: ``"information"`` (square-root information form), ``"covariance"``
            (Joseph form) or ``"auto"``: covariance when K'·m < d, else information (see
            the module docstring; both give the same result).
        gate_threshold: γ, e.g. the χ²_m quantile of a gate probability; None: no gate.
        gate_mode: what the gate does with a block beyond γ: ``"reject"`` (mask it) or
            ``"huber"`` (down-weight it by w_i, above).
        gate_statistic: the d_i² the gate compares with γ: ``"predicted"`` (against
            S_i, above) or ``"leave_one_out"`` (against the update by the step's other
            blocks, :func:`leave_one_out_mahalanobis`; one more update's cost).
        num_kept: the compaction size K' (at least the most measured blocks of any
            sample; 0 skips the update), decided by the caller without reading the
            mask back to the host; None: read from the mask here (a host read).
        blocks: the *packed* update (information form): the measured blocks as
            (sample, block) pairs, long ``(N, 2)``, each block one row of the update's
            tensors (:class:`BlockRows`), so that its cost follows the N blocks
            measured, not B·K'. It replaces ``mask``, ``num_kept``, ``compact`` and
            ``form``: the listed blocks must be measured (finite); a row's own validity
            (e.g. in front of the camera) still applies. The result is that of the
            padded update. None: padded.
        live: with ``blocks``, bool ``(N,)``: false for padding rows (the filter's
            ``compile_step`` pads to a fixed N of ``FIXED_ROWS`` or to at least 2 rows),
            which change nothing; None: all live.
        block_measurements: with ``blocks``, the listed blocks' z ``(N, m)``, gathered
            by the caller (the filter gathers a whole run's once, before its time loop:
            one pass over z instead of a scattered read at every step); None: gathered
            here from ``measurement``.
        by_row: with ``blocks``, return ``innovation``, ``innovation_cov``, ``used`` and
            ``gated`` by row, ``(N, 1, …)`` in the order of ``blocks``, instead of
            unpacked into ``(B, K, …)`` (the filter scatters a whole run's rows once,
            after its time loop).
        slots: with ``blocks``, each row's rank among its sample's rows (0, 1, … in row
            order), long ``(N,)``, each < ``num_kept`` (which must then be given): under
            ``torch.compile`` the per-sample sums scatter each row into its own slot and
            sum the slots instead of adding into its sample (:class:`BlockRows`), which
            compiled parallel code runs without atomic adds. None, or eager: scatter-add.
        checked: True: a Cholesky factorisation that fails even with jitter raises
            :class:`~torchekf.errors.FilterDivergenceError`; False (the lean step): it
            gives NaN in its samples' outputs, with no host read (the caller checks).

    Returns:
        :class:`UpdateResult`.
    """
    if form not in ("auto", "information", "covariance"):
        raise ValueError(f"form must be 'auto', 'information' or 'covariance', got {form!r}")
    if gate_mode not in GATE_MODES:
        raise ValueError(f"gate_mode must be one of {GATE_MODES}, got {gate_mode!r}")
    if gate_statistic not in GATE_STATISTICS:
        raise ValueError(f"gate_statistic must be one of {GATE_STATISTICS}, got {gate_statistic!r}")
    batch = mean.shape[0]
    d = model.state_space.tangent_dim
    _check_shape("mean", mean, (batch, model.state_space.dim), "B, n")
    _check_shape("cov", cov, (batch, d, d), "B, d, d")
    _check_shape("measurement", measurement, (batch, None, model.measurement_dim), "B, K, m")
    num_blocks = measurement.shape[1]
    index = None
    if blocks is not None:
        # Packed: one row per listed block (K = 1), its sample's state gathered.
        _check_typed("blocks", blocks, (None, 2), "N, 2 (sample, block)", _INDEX)
        n = blocks.shape[0]
        if live is not None:
            _check_typed("live", live, (n,), "N, one flag per row of blocks", _FLAG)
        if slots is not None:
            _check_typed("slots", slots, (n,), "N, one rank per row of blocks", _INDEX)
            if num_kept is None:
                raise ValueError("slots needs num_kept: the number of slots per sample")
        if n == 0:
            return _no_update(mean, cov, measurement, return_innovation_cov, by_row)
        sample, block = blocks.unbind(-1)
        rows = BlockRows(batch, sample, slots, 0 if num_kept is None else int(num_kept))
        index = block[:, None]
        present = torch.ones_like(index, dtype=torch.bool) if live is None else live[:, None]
        if block_measurements is None:
            measurement = measurement[sample, block][:, None]
        else:
            _check_shape(
                "block_measurements",
                block_measurements,
                (blocks.shape[0], model.measurement_dim),
                "N, m: one row per row of blocks",
            )
            measurement = block_measurements[:, None]
        pred, jac, valid = model.predict_rows(mean, sample, index)
        use_covariance = False
    else:
        if by_row or block_measurements is not None or slots is not None:
            raise ValueError("by_row, block_measurements and slots need blocks (the packed update)")
        rows = BlockRows(batch)
        present = measured_blocks(measurement, mask)
        kept = int(present.sum(-1).max()) if num_kept is None else int(num_kept)
        if kept == 0:
            # Nothing measured at this step in any sample (e.g. a slower sensor's off-steps).
            return _no_update(mean, cov, measurement, return_innovation_cov)
        if compact and num_blocks > 1 and kept < num_blocks:
            # Only the measured landmarks of this step enter: K' = the most any sample has.
            index = torch.argsort(present.to(torch.int8), dim=-1, descending=True, stable=True)
            index = index[:, :kept]
            present = torch.gather(present, 1, index)
            measurement = gather_blocks(measurement, index)
        pred, jac, valid = model.predict(mean, index)
        use_covariance = _covariance_form_chosen(form, present.shape[1], model.measurement_dim, d)
    used = valid & present
    gated = torch.zeros_like(used)
    root_w = used.to(mean.dtype)
    trimmed = None
    solve = _covariance_form if use_covariance else _information_form
    if gate_threshold is not None:
        s_blocks = _per_block_hph(jac, rows.of_samples(cov)) + mm(noise_chol, noise_chol.mT)
        distance = block_mahalanobis(s_blocks, pred, measurement, used, model)
        if gate_statistic == "leave_one_out":
            distance = _leave_one_out_distance(
                solve, cov, jac, pred, measurement, used, model, noise_chol, distance, checked, rows
            )
        used, root_w, gated, trimmed = apply_gate(
            used, distance, s_blocks, gate_threshold, gate_mode
        )
    weight = used.to(mean.dtype)
    # Substitute the prediction where unused so that y = 0 there and no NaN reaches
    # values or gradients through torch.where's other branch.
    z = torch.where(used[..., None], measurement, pred.detach())
    innov = model.measurement_space.local(pred, z) * weight[..., None]
    m = innov.shape[-1]
    count = rows.to_samples(weight.sum(-1)) * m
    new_delta, new_cov, nis, logdet_s = solve(
        cov, jac, innov * root_w[..., None], root_w, noise_chol, checked, rows
    )
    new_mean = model.state_space.normalize(model.state_space.retract(mean, new_delta))
    log_lik = -0.5 * (nis + logdet_s + count * math.log(2.0 * math.pi))
    if trimmed is not None:
        log_lik = log_lik + rows.to_samples(trimmed)

    innov_cov = None
    if return_innovation_cov:
        hph = _per_block_hph(jac, rows.of_samples(cov))
        innov_cov = symmetrize(hph + mm(noise_chol, noise_chol.mT)) * weight[..., None, None]
    if index is not None:
        outs = [innov, used, gated] + ([] if innov_cov is None else [innov_cov])
        if blocks is None:
            outs = [_scatter_blocks(x, index, num_blocks) for x in outs]
        elif not by_row:
            outs = [_unpack_blocks(x, blocks, batch, num_blocks, live is not None) for x in outs]
        innov, used, gated = outs[:3]
        innov_cov = outs[3] if innov_cov is not None else None
    return UpdateResult(new_mean, new_cov, log_lik, nis, count, innov, innov_cov, used, gated)


def _covariance_form_chosen(form: str, num_kept: int, m: int, d: int) -> bool:
    """Whether :func:`update` takes the covariance form: ``form`` "covariance", or "auto"
    with fewer measured scalars K'·m than the tangent dimension d."""
    return form == "covariance" or (form == "auto" and num_kept * m < d)


def packed_blocks(
    present: Tensor, pack: list[bool], fixed: bool = False
) -> list[tuple[Tensor | None, Tensor | None]]:
    """The packed update's blocks of each step, from a whole run's mask (one host read).

    Args:
        present: the measured blocks ``(B, T, K)``.
        pack: per step (T entries), whether it runs packed.
        fixed: for ``torch.compile``: pad every packed step (live false) to the fixed N
            of ``FIXED_ROWS`` that holds the run's most rows, or, past those, to at least
            2 rows and mark N dynamic, so that one compiled step serves every step.

    Returns:
        Per step t: ``(blocks (N_t, 2), live (N_t,) or None)``, the (sample, block) pairs
        measured at t in sample order (:func:`update`'s ``blocks``), padding rows (0, 0)
        after them; ``(None, None)`` where the step is not packed.
    """
    if len(pack) != present.shape[1]:
        raise ValueError(
            f"pack must have one entry per step of present (B, T, K) = {tuple(present.shape)}, "
            f"got {len(pack)}"
        )
    steps = _packed_steps(torch.nonzero(present.transpose(0, 1)), None, pack, fixed)
    return [(blocks, live) for blocks, live, _, _ in steps]


def _packed_steps(
    triples: Tensor,
    entries: Tensor | None,
    pack: list[bool],
    fixed: bool,
    ranks: Tensor | None = None,
) -> list[tuple[Tensor | None, ...]]:
    """:func:`packed_blocks` from the run's measured (t, b, k) triples ``(P, 3)``,
    sorted by t (:func:`measured_rows`), with their measurements ``(P, m)`` and their
    ranks within their (t, b) ``(P,)`` (:func:`update`'s ``slots``) split by step too
    (None: not split; ranks only where no step is padded); one entry of ``pack`` per
    step. Returns per step ``(blocks, live, z rows, slots)``, all None where the step is
    not packed."""
    steps = len(pack)
    if not any(pack):
        return [(None, None, None, None)] * steps
    counts = torch.bincount(triples[:, 0], minlength=steps).tolist()
    if not fixed:
        per_step = [
            [None] * steps if x is None else _split(x, counts)
            for x in (triples[:, 1:], entries, ranks)
        ]
        return [
            (pairs, None, z, slot) if on else (None, None, None, None)
            for pairs, z, slot, on in zip(*per_step, pack)
        ]
    # Padding rows are live false. A run whose steps have at most FIXED_ROWS[-1] rows pads
    # every packed step to one fixed N; a larger run pads to at least 2 rows (torch.compile
    # specialises sizes 0 and 1) and marks N dynamic. The steps' tensors are views of one
    # buffer each, so that every step's have the same strides (one compiled graph, not one
    # per layout); a loop of per-step pads cost more than the time loop itself at B = 1.
    most = max(c for c, on in zip(counts, pack) if on)
    fixed_rows = next((n for n in FIXED_ROWS if most <= n), None)
    sizes = [(fixed_rows or max(c, 2)) if on else 0 for c, on in zip(counts, pack)]
    covered = sum(c for c, on in zip(counts, pack) if on) == len(triples)
    if covered and sizes == [c if on else 0 for c, on in zip(counts, pack)]:
        # Nothing to pad or leave out (the rule at large B): the run's own rows. nonzero's
        # triples are column-major (strides (1, P)): a row-major copy has the padded
        # buffers' layout, one compiled graph for both and for every P, not one per layout
        # or P. Stacked from the two columns: 4× faster than a strided copy (`contiguous`;
        # 2.3 against 10.0 ms at B = 4096, T = 100, 60 landmarks).
        pairs, z = torch.stack((triples[:, 1], triples[:, 2]), 1), entries
        live = torch.ones(len(triples), dtype=torch.bool, device=triples.device)
    else:
        # Padding rows are sample 0's: ranks would repeat its slots.
        ranks = None
        device = triples.device
        starts = torch.tensor([0, *sizes], device=device).cumsum(0)
        firsts = torch.tensor([0, *counts], device=device).cumsum(0)
        t = triples[:, 0]
        # Row of triple i in the buffer: its step's start + its rank within the step.
        dest = starts[t] + torch.arange(len(t), device=device) - firsts[t]
        src, src_z = triples[:, 1:], entries
        if not covered:
            # Some measured steps run padded: their triples are left out (one index).
            keep = torch.tensor(pack, device=device)[t].nonzero().squeeze(1)
            dest, src = dest[keep], src[keep]
            src_z = None if entries is None else entries[keep]
        total = sum(sizes)
        pairs = triples.new_zeros(total, 2).index_put_((dest,), src)
        live = torch.zeros(total, dtype=torch.bool, device=device).index_fill_(0, dest, True)
        z = None
        if entries is not None:
            z = entries.new_zeros(total, entries.shape[1]).index_put_((dest,), src_z)
    buffers = [_split(x, sizes) if x is not None else None for x in (pairs, live, z, ranks)]
    out: list[tuple[Tensor | None, ...]] = []
    for step, packed in enumerate(pack):
        if not packed:
            out.append((None, None, None, None))
            continue
        views = [None if parts is None else parts[step] for parts in buffers]
        if fixed_rows is None:
            # One compiled step for every N ≥ 2, not one per N.
            for x in views:
                if x is not None:
                    torch._dynamo.mark_dynamic(x, 0)
        out.append(tuple(views))
    return out


def _split(x: Tensor, sizes: list[int]) -> tuple[Tensor, ...]:
    """``x.split(sizes)`` along dimension 0, by offsets: the same views, ≈ 6× faster
    for a run's thousands of steps (split_with_sizes converts its size list slowly)."""
    return torch.tensor_split(x, list(itertools.accumulate(sizes))[:-1])


@dataclass
class SensorSchedule:
    """How one sensor's updates run at each of a run's T steps, decided from its masks
    once, before the time loop (:meth:`ExtendedKalmanFilter.update_schedule`).

    Attributes:
        kept: per step K'_t, the most blocks any sample measures (0 skips the update;
            with ``compile_step`` the run's most, one fixed shape).
        blocks: per step the packed update's (sample, block) pairs ``(N_t, 2)``
            (:func:`update`'s ``blocks``); None where the step runs padded.
        live: per step the pairs' live flags ``(N_t,)``; None: all live.
        rows: per step the pairs' measurements ``(N_t, m)``; None where not packed, or
            where z needs a gradient (the step then reads its rows from z).
        slots: per step the pairs' ranks within their samples ``(N_t,)``
            (:func:`update`'s ``slots``); None where not packed, with padding rows, or
            without ``compile_step`` on more than one thread.
        triples: where every update of the sensor runs packed (or is skipped), the
            (t, b, k) of the run's measured blocks, in the order of the steps' rows
            ``(P, 3)``: the steps return their per-block outputs by row and the filter
            scatters them into ``(B, T, K, …)`` once, after the time loop; None: each
            step unpacks its own.
        real: with ``triples`` and padding rows, which of the steps' rows, concatenated
            over t, are real ``(Σ_t N_t,)``; None: all.
        measured: with ``triples``, the blocks they are as a mask ``(B, T, K)``, where
            known without a scatter (the sensor's mask, or its finite blocks without one);
            None: not known.
    """

    kept: list[int]
    blocks: list[Tensor | None]
    live: list[Tensor | None]
    rows: list[Tensor | None]
    slots: list[Tensor | None]
    triples: Tensor | None = None
    real: Tensor | None = None
    measured: Tensor | None = None


def measured_triples(measurement: Tensor, mask: Tensor | None) -> Tensor:
    """The measured blocks of a whole run as (t, b, k) triples, sorted by t, then b,
    then k: where :func:`measured_blocks` is true (the triples of :func:`measured_rows`).

    Args: measurement ``(B, T, K, m)``, mask ``(B, T, K)`` or None.
    Returns: long ``(P, 3)``.
    """
    return measured_rows(measurement, mask)[0]


def measured_rows(measurement: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
    """The measured blocks of a whole run, :func:`measured_triples`, with their z.

    Host reads for the ``nonzero`` and the finiteness test; for the schedule before the
    time loop. With a mask, only the masked blocks' entries are tested for finiteness: a
    run's z ``(B, T, K, m)`` is mostly unmeasured blocks, and one pass over all of it
    costs more than the rest of the schedule.

    Args: measurement ``(B, T, K, m)``, mask ``(B, T, K)`` or None.
    Returns: ``(triples, z)``: long ``(P, 3)``, (t, b, k) sorted by t, then b, then k,
    and their measurements ``(P, m)``.
    """
    triples, entries, _ = _measured_rows(measurement, mask)
    return triples, entries


def _measured_rows(
    measurement: Tensor, mask: Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """:func:`measured_rows`, and the blocks the triples are as a mask ``(B, T, K)``
    where that costs nothing more (``mask`` with every masked block finite, or the finite
    blocks without a mask); None where some masked blocks were left out."""
    measured = torch.isfinite(measurement).all(-1) if mask is None else mask
    # nonzero of a (T, B, K) transposed view reads it in (T, B, K) order, strided: a
    # contiguous copy first is faster (half the time at B = 4096, T = 100, K = 60).
    triples = torch.nonzero(_steps_first(measured))
    t, b, k = triples.unbind(-1)
    if measurement.is_contiguous():
        # One flat row index: cheaper than indexing with three index tensors.
        steps, blocks, m = measurement.shape[1:]
        entries = measurement.view(-1, m).index_select(0, _flat_block_index(t, b, k, steps, blocks))
    else:
        entries = measurement[b, t, k]
    # A finite sum means every entry is finite (an inf or NaN makes the sum inf or NaN):
    # one reduction instead of a test per entry (1 ms instead of 12 at B = 4096, T = 100,
    # 60 landmarks); a sum that overflows takes the exact test.
    if mask is None or bool(torch.isfinite(entries.detach().sum())):
        return triples, entries, measured
    finite = torch.isfinite(entries).all(-1)
    if bool(finite.all()):
        return triples, entries, measured
    return triples[finite], entries[finite], None


def _steps_first(flags: Tensor) -> Tensor:
    """A contiguous ``(T, B, K)`` copy of bool ``flags`` ``(B, T, K)``. Where each
    sample-step's K flags are whole 4-byte words (K a multiple of 4, aligned), they move
    as K/4 int32 words: a transposed copy of a quarter as many elements (B = 4096,
    T = 100, K = 60: 9.7 against 14.5 ms; with the nonzero, 29 against 34 ms)."""
    if flags.is_contiguous() and flags.shape[-1] % 4 == 0 and flags.storage_offset() % 4 == 0:
        words = flags.view(torch.int32).transpose(0, 1).contiguous()
        return words.view(torch.bool)
    return flags.transpose(0, 1).contiguous()


def _flat_block_index(t: Tensor, b: Tensor, k: Tensor, steps: int, blocks: int) -> Tensor:
    """The row of block (b, t, k) in a contiguous ``(B, T, K, …)`` tensor viewed as
    ``(B·T·K, …)``: (b·T + t)·K + k."""
    return (b * steps + t) * blocks + k


def measured_blocks(measurement: Tensor, mask: Tensor | None) -> Tensor:
    """Where a block is measured: all its entries finite and, if given, ``mask`` true.

    Args: measurement ``(*S, K, m)``, mask ``(*S, K)`` or None. Returns: ``(*S, K)``.
    """
    present = torch.isfinite(measurement).all(-1)
    return present if mask is None else present & mask


@torch.no_grad()
def block_mahalanobis(
    s_blocks: Tensor, pred: Tensor, measurement: Tensor, used: Tensor, model: ObservationModel
) -> Tensor:
    """d_i² = y_iᵀ S_i⁻¹ y_i per block, y_i = local(h_i, z_i) (detached; 0 where unused).

    Args:
        s_blocks: the blocks' own innovation covariances S_i ``(B, K, m, m)``.
        pred: h(x) ``(B, K, m)``. measurement: z ``(B, K, m)``. used: ``(B, K)``.
        model: the observation model (its residual).

    Returns:
        ``(B, K)``.
    """
    z = torch.where(used[..., None], measurement, pred)
    y = model.measurement_space.local(pred, z)
    chol, _ = small_linalg.cholesky_ex(symmetrize(s_blocks))
    white = small_linalg.solve_lower(chol, y[..., None])[..., 0]
    return torch.where(used, white.pow(2).sum(-1), 0.0)


@torch.no_grad()
def _leave_one_out_distance(
    solve, cov, jac, pred, measurement, used, model, noise_chol, predicted, checked=True, rows=None
) -> Tensor:
    """:func:`leave_one_out_mahalanobis` for :func:`update`'s blocks (detached; ``rows``
    their :class:`BlockRows`, None: padded)."""
    rows = rows or BlockRows(cov.shape[0])
    weight = used.to(cov.dtype)
    z = torch.where(used[..., None], measurement, pred)
    y = model.measurement_space.local(pred, z) * weight[..., None]
    delta, post_cov, _, _ = solve(cov, jac, y, weight, noise_chol, checked, rows)
    residual = y - mm(jac, rows.of_samples(delta)[:, None, :, None])[..., 0]
    hph = _per_block_hph(jac, rows.of_samples(post_cov))
    return leave_one_out_mahalanobis(residual, mm(noise_chol, noise_chol.mT) - hph, used, predicted)


@torch.no_grad()
def leave_one_out_mahalanobis(
    residual: Tensor, residual_cov: Tensor, used: Tensor, predicted: Tensor
) -> Tensor:
    """d_i² of each block against the update with all the *other* blocks of the step.

    With the joint update by every used block (δ, P⁺), block i's post-fit residual
    r_i = y_i − H_i δ has covariance C_i = R − H_i P⁺ H_iᵀ, and r_iᵀ C_i⁻¹ r_i equals
    e_iᵀ S_{−i}⁻¹ e_i, the Mahalanobis distance of block i from the prediction of the
    update without it (e_i its residual, S_{−i} = H_i P_{−i} H_iᵀ + R; since
    r_i = R S_{−i}⁻¹ e_i and C_i = R S_{−i}⁻¹ R). The other blocks pin down the state
    that the prior left uncertain, so an outlier hidden in a large S_i stands out.

    Args:
        residual: r_i ``(B, K, m)``. residual_cov: C_i ``(B, K, m, m)``.
        used: ``(B, K)``. predicted: the prior d_i² ``(B, K)``, kept where C_i cannot
            be factored.

    Returns:
        ``(B, K)``, 0 where unused.
    """
    chol, failed = small_linalg.cholesky_ex(symmetrize(residual_cov))
    white = small_linalg.solve_lower(chol, residual[..., None])[..., 0]
    loo = white.pow(2).sum(-1)
    good = ~failed & torch.isfinite(loo)
    return torch.where(used, torch.where(good, loo, predicted), 0.0)


def apply_gate(
    used: Tensor, distance: Tensor, s_blocks: Tensor, threshold: float, mode: str
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The gate's decision and its effect, shared by the EKF and EKF-SLAM updates.

    Blocks with d_i² > γ are ``gated``; mode ``"reject"`` masks them and charges
    :func:`trimmed_log_likelihood`, mode ``"huber"`` keeps them with
    :func:`huber_root_weight`.

    Args:
        used: the measured, valid blocks ``(B, K)``. distance: d_i² ``(B, K)``.
        s_blocks: the blocks' own S_i ``(B, K, m, m)``. threshold: γ.
        mode: ``"reject"`` or ``"huber"``.

    Returns:
        ``(used (B, K), √w_i (B, K), gated (B, K), the rejected blocks' log-likelihood
        (B,) or None)``.
    """
    gated = used & (distance > threshold)
    if mode == "huber":
        root_w = used.to(s_blocks.dtype) * huber_root_weight(distance, gated, threshold)
        return used, root_w, gated, None
    used = used & ~gated
    return used, used.to(s_blocks.dtype), gated, trimmed_log_likelihood(s_blocks, gated, threshold)


def trimmed_log_likelihood(s_blocks: Tensor, rejected: Tensor, threshold: float) -> Tensor:
    """What the rejected blocks add to the log-likelihood: each the term of a block *at*
    the gate, −½ (γ + log det S_i + m log 2π).

    A rejected block is not free: without this term, masking it would drop its cost from
    the objective, and training could lower the NLL by making clean blocks look like
    outliers (measured: a camera fit escaped to f_x +22 % with 90 % of the clean blocks
    rejected). With it each block costs −½ (min(d_i², γ) + log det S_i + m log 2π), the
    truncated-quadratic (trimmed) loss of robust statistics, which is continuous where a
    block crosses the gate (up to the blocks' correlation through the shared state).
    The gradient flows through log det S_i.

    Args:
        s_blocks: the blocks' own S_i = H_i P⁻ H_iᵀ + R ``(B, K, m, m)``.
        rejected: ``(B, K)``.
        threshold: γ.

    Returns:
        ``(B,)``.
    """
    m = s_blocks.shape[-1]
    eye = torch.eye(m, dtype=s_blocks.dtype, device=s_blocks.device)
    # Identity where not rejected, so no unused block's values reach the gradient.
    safe = torch.where(rejected[..., None, None], symmetrize(s_blocks), eye)
    chol = small_linalg.cholesky_ex(safe)[0]
    logdet = 2.0 * torch.log(chol.diagonal(dim1=-2, dim2=-1)).sum(-1)
    per_block = threshold + logdet + m * math.log(2.0 * math.pi)
    return -0.5 * torch.where(rejected, per_block, 0.0).sum(-1)


@torch.no_grad()
def huber_root_weight(distance: Tensor, beyond: Tensor, threshold: float) -> Tensor:
    """√w_i with Huber's weight w_i = min(1, √γ / d_i), on detached values.

    Scaling a block's whitened H_i and y_i by √w_i is its update with R / w_i.

    Args:
        distance: d_i² per block ``(B, K)``. beyond: blocks with d_i² > γ ``(B, K)``.
        threshold: γ.

    Returns:
        ``(B, K)``: (γ / d_i²)^¼ where ``beyond``, else 1.
    """
    return torch.where(beyond, (threshold / distance.clamp_min(threshold)).pow(0.25), 1.0)


def removed_logdet(root_w: Tensor, m: int, logdet_r: Tensor) -> Tensor:
    """What the blocks' scaling removes from Σ_i log det R: log det R for an unused block
    (√w_i = 0), 2m log √w_i = m log w_i for a down-weighted one (log det(R / w_i) =
    log det R − m log w_i), 0 for a block used as is. Args: root_w ``(B, K)``. Returns ``(B,)``."""
    scaled = 2.0 * m * torch.log(root_w.clamp_min(torch.finfo(root_w.dtype).tiny))
    return torch.where(root_w > 0, scaled, logdet_r).sum(-1)


class BlockRows:
    """How an update's per-block tensors ``(N, K, …)`` map to the batch's B samples.

    *Padded* (``sample`` None): one row per sample (N = B) holding K blocks, unmeasured
    ones masked. *Packed*: one row per measured block (K = 1), ``sample[i]`` the sample
    of row i, so that the work is proportional to the blocks measured, not to B times
    the most any sample measures.

    Per-sample sums of packed rows, Σ_{i: sample[i] = b} x_i, are a scatter-add into
    ``(B, …)`` or, with ``slot`` under ``torch.compile``, a scatter into distinct slots
    ``(B, S, …)`` summed over S: ``slot[i]`` is row i's rank among its sample's rows (0,
    1, … in row order), so that no two rows share a slot.

    Args:
        num_samples: B.
        sample: the sample of each row, long ``(N,)``; None for padded.
        slot: with ``sample``, each row's rank among its sample's rows, long ``(N,)``,
            each < ``num_slots``; None: scatter-add.
        num_slots: S, with ``slot``: at least the most rows of any sample.
    """

    def __init__(
        self,
        num_samples: int,
        sample: Tensor | None = None,
        slot: Tensor | None = None,
        num_slots: int = 0,
    ) -> None:
        self.num_samples = num_samples
        self.sample = sample
        self.slot = slot
        self.num_slots = num_slots

    def of_samples(self, x: Tensor) -> Tensor:
        """A per-sample tensor ``(B, …)`` at each row, ``(N, …)``."""
        return x if self.sample is None else x.index_select(0, self.sample)

    def to_samples(self, x: Tensor) -> Tensor:
        """Per-row values ``(N, …)`` summed per sample, ``(B, …)``."""
        if self.sample is None:
            return x
        if self.num_samples == 1:
            # Every row is sample 0's. (Also: inductor fails to generate the atomic
            # scatter of index_add into a one-element output with a dynamic row count.)
            return x.sum(0, keepdim=True)
        if self.slot is not None and torch.compiler.is_compiling():
            # Each row into its own slot, then a plain sum over the S slots: no two rows
            # share a destination, so compiled parallel code stores where index_add's
            # scatter needs an atomic add per entry (B = 4096: 3.5× slower on two threads
            # than one thread's plain adds; this 2.6× faster than the atomic scatter).
            # Eager, index_add is one call that adds the rows in order.
            slots = x.new_zeros((self.num_samples, self.num_slots) + x.shape[1:])
            return slots.index_put((self.sample, self.slot), x).sum(1)
        return x.new_zeros((self.num_samples,) + x.shape[1:]).index_add(0, self.sample, x)


def _information_form(
    cov: Tensor,
    jac: Tensor,
    innov: Tensor,
    weight: Tensor,
    noise_chol: Tensor,
    checked: bool = True,
    rows: BlockRows | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Square-root information update (module docstring), with the blocks' sums
    Λ = Σ_i m_i H_iᵀ R⁻¹ H_i and η = Σ_i m_i H_iᵀ R⁻¹ y_i formed per sample first, so
    that A = I + L_Pᵀ Λ L_P and c = C⁻¹ L_Pᵀ η.

    Args: cov P ``(B, d, d)``, jac H ``(N, K, m, d)``, innov √w_i y_i ``(N, K, m)`` (0
    where unused), weight √w_i ``(N, K)`` (m_i for a plain update: 1 used, 0 unused;
    a block with √w_i is updated with R / w_i), noise_chol L_R ``(m, m)``, checked
    (True: a failed factorisation raises; False, the lean step: it gives NaN, with no
    read back to the host), rows: the blocks' :class:`BlockRows` (None: padded, N = B).

    Returns:
        ``(δ (B, d), P⁺ (B, d, d), yᵀS⁻¹y (B,), log det S (B,))``, S of the used blocks.
    """
    rows = rows or BlockRows(cov.shape[0])
    d, m = cov.shape[-1], innov.shape[-1]
    chol_p = cholesky_with_jitter(cov, "the predicted covariance P", checked)
    # L_R⁻¹ once (m × m); applying it to all blocks is then one GEMM, not N·K tiny solves.
    eye_m = torch.eye(m, dtype=cov.dtype, device=cov.device)
    inv_chol_r = small_linalg.solve_lower(noise_chol, eye_m)
    # Right-multiplied, so that the (m × m) factor is one GEMM over all rows.
    white_y = mm(innov, inv_chol_r.mT)
    white_h = mm(jac.mT, inv_chol_r.mT).mT * weight[..., None, None]
    flat_h = white_h.reshape(white_h.shape[0], -1, d)
    lam = rows.to_samples(mm(flat_h.mT, flat_h))
    eta = rows.to_samples(mm(flat_h.mT, white_y.reshape(white_h.shape[0], -1, 1))[..., 0])
    eye = torch.eye(d, dtype=cov.dtype, device=cov.device)
    info = symmetrize(eye + mm(mm(chol_p.mT, lam), chol_p))
    chol_a = cholesky_with_jitter(info, "I + GᵀG", checked)
    # One solve for both: [W | c] = C⁻¹ [L_Pᵀ | L_Pᵀ η], then δ = L_P C⁻ᵀ c = Wᵀ c.
    w_c = small_linalg.solve_lower(
        chol_a, torch.cat((chol_p.mT, mm(chol_p.mT, eta[..., None])), -1)
    )
    w_t, c = w_c[..., :d], w_c[..., d:]
    delta = mm(w_t.mT, c)[..., 0]
    logdet_r = 2.0 * torch.log(noise_chol.diagonal()).sum()
    k = weight.shape[-1]
    per_row = torch.stack(
        (white_y.pow(2).sum((-1, -2)), k * logdet_r - removed_logdet(weight, m, logdet_r)), -1
    )
    yy, logdet_blocks = rows.to_samples(per_row).unbind(-1)
    nis = yy - c[..., 0].pow(2).sum(-1)
    logdet_a = 2.0 * torch.log(chol_a.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return delta, mm(w_t.mT, w_t), nis, logdet_a + logdet_blocks


def _covariance_form(
    cov: Tensor,
    jac: Tensor,
    innov: Tensor,
    weight: Tensor,
    noise_chol: Tensor,
    checked: bool = True,
    rows: BlockRows | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Joseph-form update with the stacked K·m innovation (module docstring).

    Args: as :func:`_information_form`; the blocks padded (one row per sample).

    Returns:
        ``(δ (B, d), P⁺ (B, d, d), yᵀS⁻¹y (B,), log det S (B,))``, S of the used blocks
        (the stacked S also holds R for the unused ones; their log det R is removed).
    """
    if rows is not None and rows.sample is not None:
        raise ValueError("the covariance form stacks each sample's blocks: pass them padded")
    batch, k, m = innov.shape
    d = cov.shape[-1]
    h = (jac * weight[..., None, None]).reshape(batch, k * m, d)
    y = innov.reshape(batch, k * m, 1)
    eye_k = torch.eye(k, dtype=cov.dtype, device=cov.device)
    noise = torch.kron(eye_k, mm(noise_chol, noise_chol.mT))
    ph = mm(cov, h.mT)
    chol_s = cholesky_with_jitter(
        symmetrize(mm(h, ph) + noise), "the innovation covariance S", checked
    )
    white_y = small_linalg.solve_lower(chol_s, y)
    # Kᵀ = S⁻¹ H P = L_S⁻ᵀ L_S⁻¹ (P Hᵀ)ᵀ, by two triangular solves (cholesky_solve
    # checks its input on the host at every call).
    gain_t = small_linalg.solve_upper(chol_s.mT, small_linalg.solve_lower(chol_s, ph.mT))
    delta = mm(gain_t.mT, y)[..., 0]
    a = torch.eye(d, dtype=cov.dtype, device=cov.device) - mm(gain_t.mT, h)
    new_cov = symmetrize(mm(mm(a, cov), a.mT) + mm(mm(gain_t.mT, noise), gain_t))
    nis = white_y.pow(2).sum((-1, -2))
    logdet_s = 2.0 * torch.log(chol_s.diagonal(dim1=-2, dim2=-1)).sum(-1)
    logdet_r = 2.0 * torch.log(noise_chol.diagonal()).sum()
    return delta, new_cov, nis, logdet_s - removed_logdet(weight, m, logdet_r)


def _per_block_hph(jac: Tensor, cov: Tensor) -> Tensor:
    """H_i P H_iᵀ per block. Args: jac ``(N, K, m, d)``, cov ``(N, d, d)``.
    Returns ``(N, K, m, m)``."""
    return mm(mm(jac, cov[:, None]), jac.mT)


def _scatter_blocks(blocks: Tensor, index: Tensor, num_blocks: int) -> Tensor:
    """Inverse of gather_blocks into zeros: out[b, index[b, j]] = blocks[b, j]."""
    extra = blocks.shape[2:]
    out = blocks.new_zeros((blocks.shape[0], num_blocks) + extra)
    idx = index.reshape(index.shape + (1,) * len(extra)).expand(*index.shape, *extra)
    return out.scatter(1, idx, blocks)


def _unpack_blocks(
    rows: Tensor, blocks: Tensor, num_samples: int, num_blocks: int, padded: bool
) -> Tensor:
    """The packed update's rows ``(N, 1, *E)`` back into zeros ``(B, K, *E)`` at their
    (sample, block) pairs ``(N, 2)``. ``padded``: padding rows point at a real block, so
    their zeros are added rather than written over it."""
    if num_samples == 1:
        # out[0, k] = Σ_n [block_n = k] row_n as a masked sum over the N rows: a
        # pointwise reduction that a compiled step fuses into its kernels, where an
        # index_put is a separate call between two of them (B = 1 is bound by such calls).
        hit = blocks[:, 1, None] == torch.arange(num_blocks, device=blocks.device)
        hit = hit.reshape(hit.shape + (1,) * (rows.dim() - 2))
        picked = torch.where(hit, rows, torch.zeros((), dtype=rows.dtype, device=rows.device))
        return (
            picked.any(0, keepdim=True) if rows.dtype == torch.bool else picked.sum(0, keepdim=True)
        )
    out = rows.new_zeros((num_samples, num_blocks) + rows.shape[2:])
    return out.index_put(tuple(blocks.unbind(-1)), rows[:, 0], accumulate=padded)


def _no_update(
    mean: Tensor, cov: Tensor, measurement: Tensor, with_cov: bool, by_row: bool = False
) -> UpdateResult:
    """The result of an update without measured blocks; its per-block outputs are zeros
    ``(B, K, …)``, or with ``by_row`` no rows ``(0, 1, …)``."""
    batch, k, m = measurement.shape
    zeros = mean.new_zeros(batch)
    rows, k = (0, 1) if by_row else (batch, k)
    innov = mean.new_zeros(rows, k, m)
    innov_cov = mean.new_zeros(rows, k, m, m) if with_cov else None
    used = torch.zeros(rows, k, dtype=torch.bool, device=mean.device)
    return UpdateResult(mean, cov, zeros, zeros, zeros, innov, innov_cov, used, used)


@dataclass
class FilterResult:
    """Outputs of :meth:`ExtendedKalmanFilter.forward` over ``(B, T)``.

    Attributes:
        mean: filtered means ``(B, T, n)``.
        cov: filtered covariances ``(B, T, d, d)``.
        log_likelihood: per-step log p(y_t | y_<t), all sensors ``(B, T)``.
        nis: per-step normalised innovation squared, all sensors ``(B, T)``.
        count: per-step number of measurement scalars used ``(B, T)``.
        innovations: per sensor ``(B, T, K, m)`` (0 where unused).
        innovation_covs: per sensor per-block S ``(B, T, K, m, m)`` (if requested).
        masks: per sensor, where a measurement was used ``(B, T, K)``.
        gated: per sensor with a gate, the measured blocks beyond it ``(B, T, K)``
            (rejected, or with ``gate_mode="huber"`` down-weighted and still in ``masks``).
    """

    mean: Tensor
    cov: Tensor
    log_likelihood: Tensor
    nis: Tensor
    count: Tensor
    innovations: dict[str, Tensor] = field(default_factory=dict)
    innovation_covs: dict[str, Tensor] = field(default_factory=dict)
    masks: dict[str, Tensor] = field(default_factory=dict)
    gated: dict[str, Tensor] = field(default_factory=dict)


def _per_gate(
    what: str, given: Mapping[str, str] | None, gates: Mapping[str, float], allowed: tuple
) -> dict[str, str]:
    """A per-gated-sensor choice among ``allowed`` (the first is the default)."""
    out = {name: allowed[0] for name in gates}
    for name, value in (given or {}).items():
        if name not in gates:
            raise ValueError(
                f"{what} names {name!r}, which has no gate; gated sensors: {sorted(gates)}"
            )
        if value not in allowed:
            raise ValueError(f"{what}[{name!r}] must be one of {allowed}, got {value!r}")
        out[name] = value
    return out


def _check_shape(name: str, t: Tensor, expected: tuple, what: str) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    ok = t.ndim == len(expected) and all(e is None or s == e for s, e in zip(t.shape, expected))
    if not ok:
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} must have shape {shown} ({what}), got {tuple(t.shape)}")


_INDEX = ((torch.int64, torch.int32), "an int64 or int32")
_FLAG = ((torch.bool,), "a bool")


def _check_typed(
    name: str, t: Tensor, expected: tuple, what: str, dtypes: tuple[tuple, str]
) -> None:
    """:func:`_check_shape`, and a TypeError naming ``name`` unless its dtype is one of
    ``dtypes`` (the allowed dtypes and how the message names them)."""
    _check_shape(name, t, expected, what)
    allowed, kind = dtypes
    if t.dtype not in allowed:
        raise TypeError(f"{name} must be {kind} tensor, got {t.dtype}")


@contextmanager
def temporarily(module: nn.Module, **settings: object) -> Iterator[None]:
    """Within the block, the filter's options ``settings`` (e.g. ``compile_step=False``)
    take the given values; those it has are restored afterwards, the others ignored
    (an EKF-SLAM has no ``compile_step``).

    ``with temporarily(ekf, compile_step=False):`` runs one-off filter runs (a
    validation pass, a report) eagerly: compiling a step for a new batch size or new
    options costs more than such a run."""
    saved = {key: getattr(module, key) for key in settings if hasattr(module, key)}
    for key in saved:
        setattr(module, key, settings[key])
    try:
        yield
    finally:
        for key, value in saved.items():
            setattr(module, key, value)


def check_dt(dt) -> float:
    """Validate a step length: a finite number > 0. Returns it as a float."""
    if isinstance(dt, Tensor):
        if dt.numel() != 1:
            raise ValueError(f"dt must be a scalar, got a tensor of shape {tuple(dt.shape)}")
        dt = dt.item()
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise TypeError(f"dt must be a number, got {dt!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"dt must be a finite number > 0 (seconds), got {value}")
    return value


class ExtendedKalmanFilter(nn.Module):
    """An EKF over a motion model and named sensors, each with its own noise module.

    Every landmark sensor needs its map here (``landmarks``); with sensors that map their
    landmarks the filter is :class:`~torchekf.slam.EKFSLAM`.

    Args:
        motion: the motion model.
        process_noise: Q, a :class:`~torchekf.noise.Covariance` of the tangent dimension.
        sensors: name → observation model.
        measurement_noise: name → per-block R (same names as ``sensors``).
        gates: name → p in (0, 1): a χ² outlier gate for that sensor, acting on a block
            whose d² = yᵀS⁻¹y exceeds the χ²_m quantile of p (e.g. 0.999; see
            :func:`update`).
        gate_modes: name → ``"reject"`` (default: mask the block) or ``"huber"``
            (down-weight it by Huber's weight, the robust alternative), for gated sensors.
        gate_statistics: name → ``"predicted"`` (default: d² against the block's own S)
            or ``"leave_one_out"`` (against the update by the step's other blocks), for
            gated sensors.
        checkpoint_every: c ≥ 1 runs the unroll in chunks of c steps with a checkpointed
            backward pass (:func:`torchekf.unroll.scan`): the same values and gradients,
            peak memory of T/c carries plus one chunk instead of all T steps'
            intermediates, for one more forward pass without recording. The chunks
            differentiate w.r.t. the run's inputs and the filter's parameters and
            buffers (a tensor a model holds otherwise gets no gradient) and have no
            second derivatives. None (default): a plain unroll.
        compile_step: run each time step (predict and all updates) through
            ``torch.compile``, built on the first run and kept for later runs of the same
            shapes; the compaction size of each sensor is then the most blocks any sample
            measures at any step, so that one compiled step serves the whole run. The
            outputs equal the uncompiled ones to round-off (tests: 1e-12). Compiling
            takes tens of seconds, so it pays on long runs (see the README's figures).

    Every run takes the *lean step*: the compaction sizes and skipped updates are read
    from the masks once, before the loop, and a failed Cholesky factorisation turns its
    samples' values into NaN instead of stopping the loop, so that no step synchronises
    with the host. A run whose log-likelihood is not finite everywhere is done again on
    the checked path, which retries a failed factorisation with jitter and raises
    :class:`~torchekf.errors.FilterDivergenceError` naming the step, the sensor and the
    sequences.
    """

    maps_landmarks = False

    def __init__(
        self,
        motion: MotionModel,
        process_noise: Covariance,
        sensors: Mapping[str, ObservationModel],
        measurement_noise: Mapping[str, Covariance],
        gates: Mapping[str, float] | None = None,
        *,
        gate_modes: Mapping[str, str] | None = None,
        gate_statistics: Mapping[str, str] | None = None,
        checkpoint_every: int | None = None,
        compile_step: bool = False,
    ) -> None:
        super().__init__()
        self.compile_step = bool(compile_step)
        self._compiled = None
        self._compile_failed = False
        if checkpoint_every is not None and (
            isinstance(checkpoint_every, bool) or int(checkpoint_every) < 1
        ):
            raise ValueError(f"checkpoint_every must be >= 1 or None, got {checkpoint_every!r}")
        self.checkpoint_every = None if checkpoint_every is None else int(checkpoint_every)
        d = motion.state_space.tangent_dim
        if process_noise.dim != d:
            raise ValueError(
                f"process_noise has dimension {process_noise.dim}, the state's tangent "
                f"dimension is {d}"
            )
        if set(sensors) != set(measurement_noise):
            raise ValueError(
                f"sensors {sorted(sensors)} and measurement_noise {sorted(measurement_noise)} "
                "must have the same names"
            )
        for name, model in sensors.items():
            # Equal spaces, not equal sizes: the update retracts in the filter's space, so
            # a sensor that assumed another (e.g. no wrapped angle) would be silently wrong.
            if model.state_space != motion.state_space:
                raise ValueError(
                    f"sensor {name!r} reads the state space {model.state_space!r}, but the "
                    f"motion model's state space is {motion.state_space!r}; build the sensor "
                    "with state_space=<the motion model's state_space>"
                )
            if getattr(model, "landmarks", 0) is None and not self.maps_landmarks:
                raise ValueError(
                    f"sensor {name!r} has no map (landmarks=None): use torchekf.slam.EKFSLAM "
                    "to map its landmarks, or give the sensor its landmarks"
                )
            if measurement_noise[name].dim != model.measurement_dim:
                raise ValueError(
                    f"measurement_noise[{name!r}] has dimension {measurement_noise[name].dim}, "
                    f"sensor {name!r} measures {model.measurement_dim} values per block"
                )
        self.motion = motion
        self.process_noise = process_noise
        self.sensors = nn.ModuleDict(dict(sensors))
        self.measurement_noise = nn.ModuleDict(dict(measurement_noise))
        self.gates: dict[str, float] = {}
        self.gate_thresholds: dict[str, float] = {}
        # Training may hold the gates off while the noise is far from right (a gate
        # judged with a wrong R rejects clean blocks or keeps outliers).
        self.gating = True
        for name, p in (gates or {}).items():
            if name not in sensors:
                raise ValueError(
                    f"gates names an unknown sensor {name!r}; sensors: {sorted(sensors)}"
                )
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 < p < 1.0:
                raise ValueError(f"gates[{name!r}] must be a probability in (0, 1), got {p!r}")
            self.gates[name] = float(p)
            dof = sensors[name].measurement_dim
            self.gate_thresholds[name] = float(chi2_quantile(float(p), dof))
        self.gate_modes = _per_gate("gate_modes", gate_modes, self.gates, GATE_MODES)
        self.gate_statistics = _per_gate(
            "gate_statistics", gate_statistics, self.gates, GATE_STATISTICS
        )

    def active_gates(self) -> dict[str, float]:
        """Sensor → χ² threshold of the gates in effect (none while ``gating`` is off)."""
        return self.gate_thresholds if self.gating else {}

    @property
    def state_dim(self) -> int:
        """n, the size of a state vector."""
        return self.motion.state_space.dim

    @property
    def tangent_dim(self) -> int:
        """d, the size of a covariance."""
        return self.motion.state_space.tangent_dim

    def _step(
        self,
        mean: Tensor,
        cov: Tensor,
        control: Tensor,
        measurements: tuple[Tensor, ...],
        masks: tuple[Tensor | None, ...],
        process_cov: Tensor,
        chols: tuple[Tensor, ...],
        dt: float,
        order: tuple[str, ...],
        kept: tuple[int, ...],
        blocks: tuple[Tensor | None, ...],
        lives: tuple[Tensor | None, ...],
        rows: tuple[Tensor | None, ...],
        slots: tuple[Tensor | None, ...],
        by_row: tuple[bool, ...],
        return_innovations: bool,
        update_form: str,
        checked: bool,
    ) -> tuple[Tensor, ...]:
        """One predict and the sensors' updates at one step, a function of tensors only
        (so that ``torch.compile`` captures it whole when ``checked`` is False).

        Args: x ``(B, n)``, P ``(B, d, d)``, u_t ``(B, du)``, per sensor of ``order``
        z_t ``(B, K, m)``, its mask ``(B, K)`` or None, L_R ``(m, m)``, K'_t, the
        packed update's (sample, block) pairs ``(N_t, 2)`` with their live flags
        ``(N_t,)``, measurements ``(N_t, m)`` and slots ``(N_t,)`` (None: padded, see
        :func:`update`) and whether its per-block outputs are returned by row; Q
        ``(d, d)``.

        Returns:
            ``(x⁺, P⁺, log p(y_t), NIS, count, *per_block, *by_rows)``: per sensor, in
            ``order``, its used mask, its gated mask (gated sensors), its innovations and
            S (``return_innovations``), as ``(B, K, …)`` in ``per_block`` or, for the
            sensors returned by row, as rows ``(N_t, 1, …)`` in ``by_rows``.
        """
        mean, cov = predict(mean, cov, self.motion, process_cov, control, dt)
        ll = control.new_zeros(control.shape[0])
        nis = torch.zeros_like(ll)
        count = torch.zeros_like(ll)
        gates = self.active_gates()
        per_block, by_rows = [], []
        for name, z, mask, chol, num_kept, pairs, live, z_rows, slot, rowwise in zip(
            order, measurements, masks, chols, kept, blocks, lives, rows, slots, by_row
        ):
            if rowwise and pairs is None:
                # A skipped step (nothing measured) of a sensor returned by row: no rows.
                res = _no_update(mean, cov, z, return_innovations, by_row=True)
            else:
                try:
                    res = update(
                        mean,
                        cov,
                        self.sensors[name],
                        chol,
                        z,
                        mask,
                        return_innovation_cov=return_innovations,
                        form=update_form,
                        gate_threshold=gates.get(name),
                        gate_mode=self.gate_modes.get(name, "reject"),
                        gate_statistic=self.gate_statistics.get(name, "predicted"),
                        num_kept=num_kept,
                        blocks=pairs,
                        live=live,
                        block_measurements=z_rows,
                        by_row=rowwise,
                        slots=slot,
                        checked=checked,
                    )
                except FilterDivergenceError as err:
                    raise err.at(sensor=name) from None
            mean, cov = res.mean, res.cov
            ll, nis, count = ll + res.log_likelihood, nis + res.nis, count + res.count
            outs = by_rows if rowwise else per_block
            outs.append(res.used)
            if name in gates:
                outs.append(res.gated)
            if return_innovations:
                outs += [res.innovation, res.innovation_cov]
        return (mean, cov, ll, nis, count, *per_block, *by_rows)

    def _generic_jacobians(self) -> list[str]:
        """The models (by their module path) that use the base classes' ``torch.func``
        Jacobian instead of an analytic one (a failed trace of torch.func inside
        torch.compile can leave autograd's state broken, so these are not tried)."""
        return [
            f"{type(module).__name__} ({name or 'the filter'})"
            for name, module in self.named_modules()
            if (isinstance(module, MotionModel) and type(module).jacobian is MotionModel.jacobian)
            or (
                isinstance(module, ObservationModel)
                and type(module).jacobian is ObservationModel.jacobian
            )
        ]

    def __getstate__(self) -> dict:
        # A compiled step is bound to this instance: a copy or an unpickled filter
        # compiles its own.
        return {**super().__getstate__(), "_compiled": None, "_compile_failed": False}

    def _compiled_step(self) -> Callable[..., tuple[Tensor, ...]]:
        """:meth:`_step` under ``torch.compile``, built on first use and kept (one
        compilation per distinct set of shapes and options). A step that torch.compile
        cannot capture (e.g. a model whose Jacobian comes from ``torch.func``) warns once
        and runs uncompiled from then on, with the same results."""
        if self._compiled is None:
            generic = self._generic_jacobians()
            if generic:
                warnings.warn(
                    f"compile_step: {', '.join(generic)} take their Jacobians from torch.func, "
                    "which torch.compile cannot capture inside the filter's step; running it "
                    "uncompiled",
                    stacklevel=3,
                )
                self._compile_failed = True
            # torch's own lowering code raises this deprecation: nothing a user can act on.
            warnings.filterwarnings(
                "ignore",
                message=r"`torch\._prims_common\.check` is deprecated",
                category=FutureWarning,
            )
            if COMPILE_BACKEND not in COMPILE_BACKENDS:
                raise ValueError(
                    f"torchekf.filter.COMPILE_BACKEND must be one of {COMPILE_BACKENDS}, "
                    f"got {COMPILE_BACKEND!r}"
                )
            inductor = COMPILE_BACKEND == "inductor"
            # Static shapes from compile_settings (entered once per run of steps), not
            # dynamic=False, which patches dynamo's config around every call.
            self._compiled = torch.compile(
                self._step, backend=COMPILE_BACKEND, options=COMPILE_OPTIONS if inductor else None
            )

        over_limit = False

        def run(*args: object) -> tuple[Tensor, ...]:
            nonlocal over_limit
            if self._compile_failed or over_limit:
                return self._step(*args)
            try:
                return self._compiled(*args)
            except torch._dynamo.exc.FailOnRecompileLimitHit:
                warnings.warn(
                    f"compile_step: the filter's step has been compiled {COMPILE_LIMIT} "
                    "times in this process (torchekf.filter.COMPILE_LIMIT; one compilation "
                    "per filter configuration, batch size, dtype and grad mode, over all "
                    "filters): this run, which needs another, runs uncompiled (the same "
                    "results); runs of the shapes already compiled still run compiled. "
                    "Keep the shapes fixed (one batch size) or raise COMPILE_LIMIT",
                    stacklevel=2,
                )
                over_limit = True
                return self._step(*args)
            except torch._dynamo.exc.TorchDynamoException as err:
                reason = str(err).strip().splitlines()[0] if str(err).strip() else ""
                warnings.warn(
                    "compile_step: torch.compile cannot compile this filter's step "
                    f"({type(err).__name__}: {reason}); running it uncompiled",
                    stacklevel=2,
                )
                self._compile_failed = True
                return self._step(*args)

        return run

    def validate_inputs(
        self,
        controls: Tensor,
        measurements: Mapping[str, Tensor],
        initial_mean: Tensor,
        initial_cov: Tensor,
        masks: Mapping[str, Tensor] | None,
    ) -> None:
        """Raise a clear error on inputs of the wrong shapes (see :meth:`forward`)."""
        n, d, du = self.state_dim, self.tangent_dim, self.motion.control_dim
        _check_shape("controls", controls, (None, None, du), "B sequences, T steps, du")
        batch, steps = controls.shape[:2]
        _check_shape("initial_mean", initial_mean, (batch, n), "B, n")
        _check_shape("initial_cov", initial_cov, (batch, d, d), "B, d, d")
        if not torch.isfinite(initial_cov).all() or not torch.isfinite(initial_mean).all():
            raise ValueError("initial_mean and initial_cov must be finite")
        if torch.linalg.cholesky_ex(initial_cov).info.any():
            raise ValueError("initial_cov must be symmetric positive definite for every sequence")
        unknown = set(measurements) - set(self.sensors)
        if unknown:
            raise ValueError(
                f"measurements has unknown sensor(s) {sorted(unknown)}; "
                f"the filter's sensors are {sorted(self.sensors)}"
            )
        for name, z in measurements.items():
            model = self.sensors[name]
            k, m = model.num_landmarks, model.measurement_dim
            _check_shape(f"measurements[{name!r}]", z, (batch, steps, k, m), "B, T, K, m")
            if masks is not None and name in masks:
                _check_shape(f"masks[{name!r}]", masks[name], (batch, steps, k), "B, T, K")
                if masks[name].dtype != torch.bool:
                    raise TypeError(f"masks[{name!r}] must be a bool tensor")
        if masks is not None:
            extra = set(masks) - set(measurements)
            if extra:
                raise ValueError(f"masks given for sensors without measurements: {sorted(extra)}")

    def forward(
        self,
        controls: Tensor,
        measurements: Mapping[str, Tensor],
        initial_mean: Tensor,
        initial_cov: Tensor,
        dt: float,
        masks: Mapping[str, Tensor] | None = None,
        *,
        return_innovations: bool = True,
        update_form: str = "auto",
    ) -> FilterResult:
        """Run the filter over a batch of sequences.

        Args:
            controls: u ``(B, T, du)``.
            measurements: sensor name → z ``(B, T, K, m)``; sensors may be omitted.
                Non-finite entries count as missing.
            initial_mean: belief mean at step −1, ``(B, n)``.
            initial_cov: belief covariance at step −1, ``(B, d, d)``.
            dt: step length τ > 0 in seconds.
            masks: sensor name → bool ``(B, T, K)``, true where measured (default: all).
            return_innovations: also keep innovations and per-block S per step.
            update_form: ``"auto"``, ``"information"`` or ``"covariance"`` (see
                :func:`update`; the result is the same, the cost is not).

        Returns:
            :class:`FilterResult`.
        """
        dt = check_dt(dt)
        if update_form not in ("auto", "information", "covariance"):
            raise ValueError(
                f"update_form must be 'auto', 'information' or 'covariance', got {update_form!r}"
            )
        # All input checks, not only shapes: types, dtypes, devices, B, T ≥ 1, finite
        # values, a symmetric positive-definite initial_cov, the models' output shapes.
        from torchekf.checks import check_filter_inputs  # torchekf.checks imports this module

        check_filter_inputs(self, controls, measurements, initial_mean, initial_cov, masks, dt)
        masks = masks or {}
        # The filter's sensor order, whatever the order of ``measurements``: sequential
        # updates of nonlinear sensors do not commute.
        order = tuple(name for name in self.sensors if name in measurements)
        # The schedule holds a few tensors per step until the run ends: with the collector
        # running they would be promoted to its oldest generation, whose full passes
        # they then trigger (collector_paused).
        with collector_paused():
            schedules = self.update_schedule(measurements, masks, order, update_form)
            args = (controls, measurements, masks, initial_mean, initial_cov, dt, order, schedules)
            result = self._unroll(*args, return_innovations, update_form, checked=False)
        if not bool(torch.isfinite(result.log_likelihood).all()):
            # A factorisation failed (or a model returned inf/NaN) somewhere: redo the run
            # on the checked path, which retries a failed Cholesky with jitter and raises
            # FilterDivergenceError naming the step, the sensor and the sequences.
            result = self._unroll(*args, return_innovations, update_form, checked=True)
        return result

    def update_schedule(
        self,
        measurements: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        order: tuple[str, ...],
        update_form: str = "auto",
    ) -> dict[str, SensorSchedule]:
        """How each sensor's update runs at each step, decided from the masks once,
        before the time loop (a few host reads per sensor, :func:`measured_rows`,
        instead of reads at every step).

        Args:
            measurements: sensor → z ``(B, T, K, m)``.
            masks: sensor → bool ``(B, T, K)`` (absent: all measured).
            order: the sensors to schedule.
            update_form: as :meth:`forward`.

        Returns:
            sensor → :class:`SensorSchedule`. The information form's steps of a sensor
            with several blocks run packed (one row per measured block, not B·K'), the
            covariance form's stay padded (it stacks each sample's blocks).
        """
        schedules = {}
        for name in order:
            z = measurements[name]
            batch, steps = z.shape[:2]
            triples, entries, measured = _measured_rows(z, masks.get(name))
            step_sample = triples[:, 0] * batch + triples[:, 1]
            per_sample = torch.bincount(step_sample, minlength=steps * batch)
            kept = per_sample.view(steps, batch).amax(1).tolist()
            most = max(kept)
            if self.compile_step and most > 0:
                # One fixed size: a compiled step is built once per distinct shape.
                kept = [most if k else 0 for k in kept]
            d = self.tangent_dim
            packs = {
                k: z.shape[2] > 1
                and k > 0
                and not _covariance_form_chosen(update_form, k, z.shape[3], d)
                for k in set(kept)
            }
            pack = [packs[k] for k in kept]
            # A z that needs a gradient is read by the steps themselves (an input of the
            # checkpointed unroll's chunks), not gathered here.
            gathered = None if z.requires_grad else entries
            ranks = None
            if self.compile_step and torch.get_num_threads() > 1:
                # Slots pay where the compiled code runs on several threads (its
                # scatter-add is then atomic adds); on one it adds plainly, cheaper than
                # the slots' (B, S, …) buffer (B = 256 forward+backward: 143 against 163
                # ms). Each triple's rank among its (t, b)'s: the triples are sorted by
                # t, then b, so it is its index less that of its (t, b)'s first.
                firsts = per_sample.cumsum(0) - per_sample
                ranks = torch.arange(len(triples), device=z.device) - firsts[step_sample]
            steps_plan = _packed_steps(triples, gathered, pack, self.compile_step, ranks)
            blocks, live, rows, slots = (list(x) for x in zip(*steps_plan))
            schedule = SensorSchedule(kept, blocks, live, rows, slots)
            if any(pack) and all(on or k == 0 for on, k in zip(pack, kept)):
                schedule.triples, schedule.measured = triples, measured
                flags = [f for f in live if f is not None]
                if flags and sum(f.shape[0] for f in flags) != len(triples):
                    # Padding rows (only compile_step pads): the real ones are marked live.
                    schedule.real = torch.cat(flags)
            schedules[name] = schedule
        return schedules

    def _unroll(
        self,
        controls: Tensor,
        measurements: Mapping[str, Tensor],
        masks: Mapping[str, Tensor],
        initial_mean: Tensor,
        initial_cov: Tensor,
        dt: float,
        order: tuple[str, ...],
        schedules: Mapping[str, SensorSchedule],
        return_innovations: bool,
        update_form: str,
        checked: bool,
    ) -> FilterResult:
        """The scan over t of :meth:`_step` (see :meth:`forward`). ``checked=False`` is
        the lean step: no host synchronisation, a failed Cholesky factor becomes NaN;
        ``checked=True`` checks every factorisation (and always runs uncompiled)."""
        process_cov = self.process_noise.matrix()
        chols = tuple(self.measurement_noise[name].cholesky() for name in order)
        gates = self.active_gates()
        compiled = self.compile_step and not checked
        step_fn = self._compiled_step() if compiled else self._step
        by_row = tuple(schedules[name].triples is not None for name in order)
        plan = [schedules[name] for name in order]
        recording = torch.is_grad_enabled()
        if compiled:
            # The compiled step's own outputs are contiguous: so must its first inputs be
            # (an expanded initial_cov would be a second graph).
            initial_mean, initial_cov = initial_mean.contiguous(), initial_cov.contiguous()
        num_sensors = len(order)
        steps = controls.shape[1]

        def at_each_step(per_sensor: list) -> list[tuple]:
            """Per step, the sensors' entries: [sensor][t] → [t][sensor]."""
            return list(zip(*per_sensor)) if per_sensor else [()] * steps

        # The steps' arguments built once, before the loop, by unbind and zip (C loops)
        # rather than by indexing and a generator per step: a B = 1 step costs ≈ 100 µs,
        # of which these took several. A run without gradients reads its controls and
        # measurements here too; a checkpointed chunk's steps read them from the chunk's
        # inputs (detached copies) and index those.
        fields = ("kept", "blocks", "live", "rows", "slots")
        schedule_at = list(zip(*(at_each_step([getattr(s, f) for s in plan]) for f in fields)))
        masks_at = at_each_step(
            [masks[name].unbind(1) if name in masks else [None] * steps for name in order]
        )
        inputs_at = None
        if not recording:
            inputs_at = list(
                zip(controls.unbind(1), at_each_step([measurements[n].unbind(1) for n in order]))
            )

        def step(
            t: int, carry: tuple[Tensor, ...], inputs: tuple[Tensor, ...]
        ) -> tuple[tuple[Tensor, ...], tuple]:
            q, u, *rest = inputs
            chol_rs, zs = tuple(rest[:num_sensors]), rest[num_sensors:]
            u_t, z_t = inputs_at[t] if inputs_at else (u[:, t], tuple(z[:, t] for z in zs))
            kept_t, blocks_t, live_t, rows_t, slots_t = schedule_at[t]
            # With gradients recorded the first step runs eager: its belief does not
            # require grad where the later ones do, a second compiled graph for one step.
            out = (step_fn if t > 0 or not recording else self._step)(
                *carry,
                u_t,
                z_t,
                masks_at[t],
                q,
                chol_rs,
                dt,
                order,
                kept_t,
                blocks_t,
                live_t,
                rows_t,
                slots_t,
                by_row,
                return_innovations,
                update_form,
                checked,
            )
            return out[:2], out

        per_sensor = 1 + 2 * return_innovations
        num_rows = sum(per_sensor + (name in gates) for name, r in zip(order, by_row) if r)
        _, outs = scan(
            step,
            (initial_mean, initial_cov),
            controls.shape[1],
            self.checkpoint_every,
            inputs=(process_cov, controls, *chols, *(measurements[name] for name in order)),
            leaves=(*self.parameters(), *self.buffers()),
            num_rows=num_rows,
            context=compile_settings if compiled else nullcontext,
        )
        mean, cov, ll, nis, count, *rest = outs
        per_block = iter(rest[: len(rest) - num_rows])
        rows = iter(rest[len(rest) - num_rows :])
        result = FilterResult(mean=mean, cov=cov, log_likelihood=ll, nis=nis, count=count)
        for name, rowwise in zip(order, by_row):
            kinds = [result.masks] + ([result.gated] if name in gates else [])
            if return_innovations:
                kinds += [result.innovations, result.innovation_covs]
            for into in kinds:
                value = next(rows if rowwise else per_block)
                if not rowwise:
                    into[name] = value
                elif into is result.masks:
                    into[name] = used_blocks(value, schedules[name], measurements[name].shape[:3])
                else:
                    into[name] = scatter_rows(value, schedules[name], measurements[name].shape[:3])
        return result


def used_blocks(used: Tensor, schedule: SensorSchedule, shape: torch.Size) -> Tensor:
    """The run's used-block mask from the steps' per-row flags: :func:`scatter_rows`,
    or, where the schedule knows its blocks' mask, that mask with its unused rows'
    blocks cleared (a copy of B·T·K flags and a scatter of the few unused rows instead of
    a scatter of every row: ≈ 3 against 13 ms at B = 4096, T = 100, 60 landmarks).

    Args:
        used: the steps' rows' flags, concatenated over t, bool ``(Σ_t N_t, 1)``.
        schedule: the sensor's schedule (its ``triples``, ``real`` and ``measured``).
        shape: ``(B, T, K)``.

    Returns:
        bool ``(B, T, K)``, contiguous.
    """
    if schedule.measured is None:
        return scatter_rows(used, schedule, shape)
    out = schedule.measured.clone(memory_format=torch.contiguous_format)
    t, b, k = schedule.triples[~_real_rows(used, schedule)].unbind(-1)
    out.view(-1)[_flat_block_index(t, b, k, shape[1], shape[2])] = False
    return out


def scatter_rows(rows: Tensor, schedule: SensorSchedule, shape: torch.Size) -> Tensor:
    """A run's per-block outputs returned by row (:class:`SensorSchedule`'s
    ``triples``), into zeros at their blocks.

    Args:
        rows: the steps' rows, concatenated over t ``(Σ_t N_t, 1, *E)``.
        schedule: the sensor's schedule (its ``triples`` and ``real``).
        shape: ``(B, T, K)``.

    Returns:
        ``(B, T, K, *E)``: out[b, t, k] = the row of block (t, b, k); 0 where unmeasured.
    """
    rows = _real_rows(rows, schedule)
    batch, steps, blocks = shape
    t, b, k = schedule.triples.unbind(-1)
    # One flat index into (B·T·K, *E): half the time of indexing with three tensors.
    flat = rows.new_zeros((batch * steps * blocks,) + rows.shape[1:])
    flat = flat.index_put((_flat_block_index(t, b, k, steps, blocks),), rows)
    return flat.view(tuple(shape) + rows.shape[1:])


def _real_rows(rows: Tensor, schedule: SensorSchedule) -> Tensor:
    """The steps' rows ``(Σ_t N_t, 1, *E)`` less the padding rows: ``(P, *E)``, in the
    order of the schedule's ``triples``."""
    return rows[:, 0] if schedule.real is None else rows[schedule.real, 0]
