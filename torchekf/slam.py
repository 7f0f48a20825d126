"""EKF-SLAM: the landmarks are part of the state, and each is initialised by the mapping
function of the sensor that first sees it.

State: the robot x_r (any motion model's space, tangent d_r) and N landmark *slots* of w
coordinates each (w = 3 for cameras, stereo, 3-D lidars and landmark positions; 2 for
planar range-bearing), so the mean is (x_r, m_1 … m_N) and the covariance is
d × d with d = d_r + N·w. Data association is by ID: measurement block k of a mapping
sensor (a :class:`~torchekf.models.landmark.LandmarkSensor` built without a map) is slot
k. A slot is *inactive* until its first observation, *active* afterwards; activity
differs per sequence, shapes stay fixed, and an inactive slot (mean 0, covariance rows
and columns 0) enters no value, likelihood or gradient. Activity follows from the masks
alone, so it is decided once, before the time loop.

Per step t (the time convention of :mod:`torchekf.filter`):

1. **Predict.** Landmarks are static: x_r⁺ = f(x_r, u), and with F = ∂f/∂x_r only the
   robot rows and columns change,

       P_rr ← F P_rr Fᵀ + Q,    P_rm ← F P_rm,    P_mm unchanged        (O(d_r² d)).

2. **Update** with every observed landmark that was already active (one joint update per
   sensor; sensors that do not see landmarks update the robot the same way with H_m = 0).
   Block i measures z_i = h(x_r, m_i): its Jacobian has nonzeros only in the robot's
   and that landmark's columns, H_i = [H_r,i, 0 … H_m,i … 0], so with the rows P_r· and
   P_{m_i}· of P (never a dense (K·m × d) H):

       (HP)_i = H_r,i P_r· + H_m,i P_{m_i}·            ((K·m) × d in all)
       S = (HP) Hᵀ + blockdiag(R) = L_S L_Sᵀ,  W = L_S⁻¹ (HP),  ỹ = L_S⁻¹ y
       δ = Wᵀ ỹ,   P⁺ = P − Wᵀ W,   log p(y) = −½ (‖ỹ‖² + log det S + M log 2π).

   This equals the dense update P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ, K = P Hᵀ S⁻¹
   (tests compare the two), at O(M d²) instead of O(d³). The robot part of δ is retracted
   on its manifold; the landmark part is added.
3. **Initialise** every landmark seen for the first time, from the updated belief, with
   the mapping function m = g(x_r, z) (its Jacobians G_x, G_z):

       m_new = g(x_r, z),   P_{new,new} = G_x P_rr G_xᵀ + G_z R G_zᵀ,   P_{new,·} = G_x P_r·

   (the cross-covariances with the robot and every active landmark; two landmarks first
   seen at the same step are correlated through G_x P_rr G_xᵀ). The initialising
   measurement is consumed by g: it contributes no innovation and no likelihood term.
   Gradients reach R and the calibration (e.g. K⁻¹ in a camera's g) through it.

With ``first_estimate_jacobians`` the Jacobians of a landmark's measurements are
evaluated at its first estimate m̂_first (the prediction still uses the current
estimate), the landmark half of the first-estimates EKF that curbs EKF-SLAM's
over-confidence. ``checkpoint_every`` runs the unroll with a checkpointed backward pass
(:func:`torchekf.unroll.scan`), since the (B, d, d) covariance of every step would
otherwise be kept for the gradient.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchekf.errors import FilterDivergenceError
from torchekf.filter import (
    ExtendedKalmanFilter,
    FilterResult,
    _check_shape,
    _scatter_blocks,
    apply_gate,
    block_mahalanobis,
    check_dt,
    cholesky_with_jitter,
    leave_one_out_mahalanobis,
    removed_logdet,
    symmetrize,
)
from torchekf.models.base import MotionModel, ObservationModel, gather_blocks
from torchekf.models.landmark import LandmarkSensor
from torchekf.noise import Covariance
from torchekf.unroll import scan

__all__ = ["EKFSLAM", "SlamResult", "is_mapping_sensor", "slam_version"]


def is_mapping_sensor(model: ObservationModel) -> bool:
    """A landmark sensor without a map: its landmarks are SLAM state slots."""
    return isinstance(model, LandmarkSensor) and model.landmarks is None


@dataclass
class SlamResult(FilterResult):
    """Outputs of :meth:`EKFSLAM.forward` over ``(B, T)``: the robot's as in
    :class:`~torchekf.filter.FilterResult` (``mean`` ``(B, T, n_r)``, ``cov``
    ``(B, T, d_r, d_r)``), and

    Attributes:
        landmarks: landmark means ``(B, T, N, w)`` (0 where inactive).
        landmark_cov: their covariances, the diagonal blocks ``(B, T, N, w, w)``.
        landmark_active: ``(B, T, N)`` bool, true once a slot is initialised.
        final_cov: the joint covariance after the last step ``(B, d, d)``, d = d_r + N w
            (robot first, then the slots in order).
    """

    landmarks: Tensor | None = None
    landmark_cov: Tensor | None = None
    landmark_active: Tensor | None = None
    final_cov: Tensor | None = None


def _order(present: Tensor, kept: int) -> Tensor:
    """The ``kept`` block indices per sample, present ones first ``(B, kept)``."""
    order = torch.argsort(present.to(torch.int8), dim=-1, descending=True, stable=True)
    return order[:, :kept]


def _permute_blocks(t: Tensor, perm: Tensor, dim: int = 1) -> Tensor:
    """out[b, …, r, …] = t[b, …, perm[b, r], …] along ``dim`` (blocks / slots).

    Args:
        t: ``(B, …, N, …)`` with N at ``dim``.
        perm: ``(B, N)`` long.
    """
    shape = [perm.shape[0]] + [1] * (t.ndim - 1)
    shape[dim] = perm.shape[1]
    return torch.gather(t, dim, perm.reshape(shape).expand(*t.shape[:dim], -1, *t.shape[dim + 1 :]))


def _grow(cov: Sequence[Tensor], size: int) -> tuple[Tensor, Tensor, Tensor]:
    """(P_rr, P_rm, P_mm) with zero landmark rows and columns up to D = ``size``."""
    p_rr, p_rm, p_mm = cov
    extra = size - p_mm.shape[-1]
    if extra == 0:
        return p_rr, p_rm, p_mm
    pad = torch.nn.functional.pad
    return p_rr, pad(p_rm, (0, extra)), pad(p_mm, (0, extra, 0, extra))


def _slot_rows(slots: Tensor, offset: int, width: int) -> Tensor:
    """Covariance rows of slots: offset + slot·w + (0..w−1), ``(B, K·w)``."""
    lanes = torch.arange(width, device=slots.device)
    return (offset + slots[..., None] * width + lanes).reshape(slots.shape[0], -1)


def _blocks_of(slots: Tensor, width: int) -> Tensor:
    """Columns of the slots in P_mm (or P_rm): slot·w + (0..w−1), ``(B, K·w)``."""
    return _slot_rows(slots, 0, width)


def _structured_update(
    cov: tuple[Tensor, Tensor, Tensor],
    jac_robot: Tensor,
    jac_landmark: Tensor | None,
    cols: Tensor | None,
    innov: Tensor,
    weight: Tensor,
    noise_chol: Tensor,
) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor], Tensor, Tensor]:
    """The joint update of step 2 of the module docstring, on P = [[P_rr, P_rm],
    [P_rmᵀ, P_mm]] kept as its three blocks.

    Args:
        cov: ``(P_rr (B, d_r, d_r), P_rm (B, d_r, D), P_mm (B, D, D))``, D = A·w for the
            A slots active so far.
        jac_robot: H_r ``(B, K, m, d_r)``.
        jac_landmark: H_m ``(B, K, m, w)``, or None for a sensor that sees no landmark.
        cols: the measured slots' columns in P_mm ``(B, K·w)`` (with ``jac_landmark``).
        innov: √w_i y_i ``(B, K, m)`` (0 where unused).
        weight: √w_i ``(B, K)``: 1 for used blocks, 0 else, or Huber's √w_i for a
            down-weighted block (updated with R / w_i).
        noise_chol: L_R ``(m, m)``.

    Returns:
        ``(δ_r (B, d_r), δ_m (B, D), P⁺ blocks, yᵀS⁻¹y (B,), log det S (B,))``, S of
        the used blocks.
    """
    p_rr, p_rm, p_mm = cov
    batch, k, m = innov.shape
    size = p_mm.shape[-1]
    h_r = (jac_robot * weight[..., None, None]).reshape(batch, k * m, -1)
    # (HP) split into its robot and landmark columns.
    hp_r = h_r @ p_rr
    hp_m = h_r @ p_rm
    if jac_landmark is not None:
        width = jac_landmark.shape[-1]
        h_m = jac_landmark * weight[..., None, None]
        p_mr = torch.gather(p_rm, 2, cols[:, None, :].expand(-1, p_rr.shape[-1], -1))
        p_mr = p_mr.mT.reshape(batch, k, width, -1)
        rows = torch.gather(p_mm, 1, cols[..., None].expand(-1, -1, size))
        hp_r = hp_r + torch.einsum("bkmw,bkwr->bkmr", h_m, p_mr).reshape(batch, k * m, -1)
        rows = rows.reshape(batch, k, width, size)
        hp_m = hp_m + torch.einsum("bkmw,bkwd->bkmd", h_m, rows).reshape(batch, k * m, size)
    s = hp_r @ h_r.mT
    if jac_landmark is not None:
        at = torch.gather(hp_m, 2, cols[:, None, :].expand(-1, k * m, -1))
        at = at.reshape(batch, k * m, k, width)
        s = s + torch.einsum("bikw,bkmw->bikm", at, h_m).reshape(batch, k * m, k * m)
    eye_k = torch.eye(k, dtype=s.dtype, device=s.device)
    s = symmetrize(s + torch.kron(eye_k, noise_chol @ noise_chol.mT))
    chol_s = cholesky_with_jitter(s, "the innovation covariance S")
    eye = torch.eye(k * m, dtype=s.dtype, device=s.device).expand(batch, -1, -1)
    inv_chol = torch.linalg.solve_triangular(chol_s, eye, upper=False)
    white_r, white_m = inv_chol @ hp_r, inv_chol @ hp_m
    white_y = inv_chol @ innov.reshape(batch, k * m, 1)
    delta_r = (white_r.mT @ white_y)[..., 0]
    delta_m = (white_m.mT @ white_y)[..., 0]
    new = (
        symmetrize(torch.baddbmm(p_rr, white_r.mT, white_r, alpha=-1.0)),
        torch.baddbmm(p_rm, white_r.mT, white_m, alpha=-1.0),
        symmetrize(torch.baddbmm(p_mm, white_m.mT, white_m, alpha=-1.0)),
    )
    nis = white_y.pow(2).sum((-1, -2))
    logdet_r = 2.0 * torch.log(noise_chol.diagonal()).sum()
    logdet = 2.0 * torch.log(chol_s.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return delta_r, delta_m, new, nis, logdet - removed_logdet(weight, m, logdet_r)


def _initialise(
    landmarks: Tensor,
    first: Tensor,
    cov: tuple[Tensor, Tensor, Tensor],
    slots: Tensor,
    new: Tensor,
    points: Tensor,
    jac_robot: Tensor,
    jac_measurement: Tensor,
    noise_chol: Tensor,
) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
    """Step 3 of the module docstring for the K'' slots ``slots`` (``new`` marks the
    entries that are initialised; the others are padding and keep their values).

    Args:
        landmarks, first: current and first-estimate landmark means ``(B, N, w)``.
        cov: ``(P_rr, P_rm, P_mm)`` with the new slots' rows and columns (zero) in place.
        slots: ``(B, K'')`` slot indices (distinct per sample).
        new: ``(B, K'')`` bool.
        points: g(x_r, z) ``(B, K'', w)``.
        jac_robot: G_x ``(B, K'', w, d_r)``.
        jac_measurement: G_z ``(B, K'', w, m)``.
        noise_chol: L_R ``(m, m)``.

    Returns:
        ``(landmarks, first, (P_rr, P_rm, P_mm))`` with the new slots set.
    """
    p_rr, p_rm, p_mm = cov
    batch, count, width = points.shape
    size = count * width
    mask = new[..., None]
    index = slots[..., None].expand(-1, -1, width)
    landmarks = landmarks.scatter(1, index, torch.where(mask, points, landmarks.gather(1, index)))
    first = first.scatter(1, index, torch.where(mask, points, first.gather(1, index)))
    cols = _blocks_of(slots, width)
    row_new = mask.expand(-1, -1, width).reshape(batch, size)
    # P_{new, r} = G_x P_rr: columns of P_rm.
    g_x = jac_robot.reshape(batch, size, -1)
    old_mr = torch.gather(p_rm, 2, cols[:, None, :].expand(-1, p_rr.shape[-1], -1))
    p_rm = p_rm.scatter(
        2,
        cols[:, None, :].expand(-1, p_rr.shape[-1], -1),
        torch.where(row_new[:, None, :], (g_x @ p_rr).mT, old_mr),
    )
    # P_{new, m} = G_x P_rm: rows (and columns) of P_mm; among the slots of this call the
    # joint block G_x P_rr G_xᵀ + G_z R G_zᵀ where both are new, and a padding row takes
    # at a new slot's column that slot's cross term (P_mm stays symmetric).
    full = p_mm.shape[-1]
    old = torch.gather(p_mm, 1, cols[..., None].expand(-1, -1, full))
    rows = torch.where(row_new[..., None], g_x @ p_rm, old)
    block = g_x @ p_rr @ g_x.mT
    noise = jac_measurement @ (noise_chol @ noise_chol.mT) @ jac_measurement.mT
    eye = torch.eye(count, dtype=p_mm.dtype, device=p_mm.device)
    block = block + (eye[None, :, None, :, None] * noise[:, :, :, None, :]).reshape(
        batch, size, size
    )
    within = torch.gather(rows, 2, cols[:, None, :].expand(-1, size, -1))
    within = torch.where(row_new[:, :, None] & row_new[:, None, :], symmetrize(block), within)
    within = torch.where(row_new[:, :, None], within, within.mT)
    rows = rows.scatter(2, cols[:, None, :].expand(-1, size, -1), within)
    p_mm = p_mm.scatter(1, cols[..., None].expand(-1, -1, full), rows)
    p_mm = p_mm.scatter(2, cols[:, None, :].expand(-1, full, -1), rows.mT)
    return landmarks, first, (p_rr, p_rm, p_mm)


class EKFSLAM(ExtendedKalmanFilter):
    """EKF-SLAM over a motion model, mapping sensors and other sensors (module docstring).

    Every mapping sensor (a landmark sensor built with ``landmarks=None``) shares the N
    slots: they must agree on N and w, and have a mapping function. The other sensors
    (a GPS, an IMU, a landmark sensor with a known map) update the robot (and, through
    the cross-covariances, the landmarks).

    Args:
        motion, process_noise, sensors, measurement_noise, gates: as
            :class:`~torchekf.filter.ExtendedKalmanFilter` (a gate compares each block's
            d² with its own S_i, with the landmark's covariance in it).
        checkpoint_every: as :class:`~torchekf.filter.ExtendedKalmanFilter`; here the
            carry is the joint covariance's blocks.
        first_estimate_jacobians: evaluate landmark measurement Jacobians at each
            landmark's first estimate.
    """

    maps_landmarks = True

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
        first_estimate_jacobians: bool = False,
    ) -> None:
        super().__init__(
            motion,
            process_noise,
            sensors,
            measurement_noise,
            gates,
            gate_modes=gate_modes,
            gate_statistics=gate_statistics,
            checkpoint_every=checkpoint_every,
        )
        mapping = [name for name, model in sensors.items() if is_mapping_sensor(model)]
        if not mapping:
            raise ValueError(
                "EKFSLAM needs a mapping sensor: a landmark sensor built with landmarks=None "
                "(and num_landmarks); every sensor given has a map"
            )
        shapes = {(sensors[n].num_landmarks, sensors[n].landmark_dim) for n in mapping}
        if len(shapes) != 1:
            raise ValueError(
                f"mapping sensors {mapping} must share the slots: same num_landmarks and "
                f"landmark_dim, got {sorted(shapes)}"
            )
        for name in mapping:
            if not sensors[name].has_inverse:
                raise ValueError(
                    f"mapping sensor {name!r} ({type(sensors[name]).__name__}) has no mapping "
                    "function (inverse) to initialise landmarks with"
                )
        self.mapping_sensors = tuple(mapping)
        ((self.num_slots, self.landmark_dim),) = shapes
        self.first_estimate_jacobians = bool(first_estimate_jacobians)

    @property
    def joint_dim(self) -> int:
        """d = d_r + N w, the size of the joint covariance."""
        return self.tangent_dim + self.num_slots * self.landmark_dim

    def _initial_map(
        self,
        batch: int,
        like: Tensor,
        initial_landmarks: Tensor | None,
        initial_landmark_cov: Tensor | None,
        initial_active: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Landmark means ``(B, N, w)``, their covariance ``(B, N w, N w)`` and activity
        ``(B, N)`` at step −1 (all inactive unless given)."""
        n, w = self.num_slots, self.landmark_dim
        if initial_active is None:
            if initial_landmarks is not None or initial_landmark_cov is not None:
                raise ValueError("initial_landmarks / initial_landmark_cov need initial_active")
            zeros = like.new_zeros(batch, n, w)
            active = torch.zeros(batch, n, dtype=torch.bool, device=like.device)
            return zeros, like.new_zeros(batch, n * w, n * w), active
        _check_shape("initial_active", initial_active, (batch, n), "B, N")
        if initial_active.dtype != torch.bool:
            raise TypeError("initial_active must be a bool tensor (B, N)")
        if initial_landmarks is None:
            raise ValueError("initial_active needs initial_landmarks (B, N, w)")
        _check_shape("initial_landmarks", initial_landmarks, (batch, n, w), "B, N, w")
        cov = like.new_zeros(batch, n * w, n * w)
        if initial_landmark_cov is not None:
            _check_shape(
                "initial_landmark_cov", initial_landmark_cov, (batch, n * w, n * w), "B, N w, N w"
            )
            cov = initial_landmark_cov
        keep = initial_active[..., None].expand(-1, -1, w).reshape(batch, n * w)
        cov = cov * (keep[:, :, None] & keep[:, None, :])
        landmarks = initial_landmarks * initial_active[..., None]
        return landmarks, cov, initial_active

    def forward(
        self,
        controls: Tensor,
        measurements: Mapping[str, Tensor],
        initial_mean: Tensor,
        initial_cov: Tensor,
        dt: float,
        masks: Mapping[str, Tensor] | None = None,
        *,
        return_innovations: bool = False,
        update_form: str = "auto",
        initial_landmarks: Tensor | None = None,
        initial_landmark_cov: Tensor | None = None,
        initial_active: Tensor | None = None,
    ) -> SlamResult:
        """Run EKF-SLAM over a batch of sequences.

        Args:
            controls, measurements, initial_mean, initial_cov, dt, masks: as
                :meth:`ExtendedKalmanFilter.forward` (the initial belief is the robot's:
                ``(B, n_r)``, ``(B, d_r, d_r)``); a mapping sensor's block k is slot k.
            return_innovations, update_form: accepted for the same call signature; the
                SLAM update is always the structured covariance form and keeps no
                per-step innovations.
            initial_landmarks: ``(B, N, w)`` landmarks known at step −1 (with
                ``initial_active``); their cross-covariance with the robot is 0.
            initial_landmark_cov: ``(B, N w, N w)`` their covariance (default 0: exact).
            initial_active: ``(B, N)`` bool, the slots active at step −1.

        Returns:
            :class:`SlamResult`.
        """
        dt = check_dt(dt)
        from torchekf.checks import check_filter_inputs  # torchekf.checks imports the filter

        check_filter_inputs(self, controls, measurements, initial_mean, initial_cov, masks, dt)
        masks = dict(masks or {})
        batch, steps = controls.shape[:2]
        d_r, w, n = self.tangent_dim, self.landmark_dim, self.num_slots
        present = {}
        for name, z in measurements.items():
            seen = torch.isfinite(z).all(-1)
            present[name] = seen & masks[name] if name in masks else seen
        landmarks, map_cov, active0 = self._initial_map(
            batch, initial_mean, initial_landmarks, initial_landmark_cov, initial_active
        )
        first_seen = self._first_seen(present, active0, steps)
        # Slots in the order they become active, per sequence: the active ones are then a
        # prefix, and each step works on the covariance of the slots active so far.
        perm = torch.argsort(first_seen, dim=1, stable=True)
        measurements = dict(measurements)
        for name in self.mapping_sensors:
            if name in measurements:
                measurements[name] = _permute_blocks(measurements[name], perm, dim=2)
                present[name] = _permute_blocks(present[name], perm, dim=2)
        first_sorted = torch.gather(first_seen, 1, perm)
        landmarks = _permute_blocks(landmarks, perm)
        lanes = _slot_rows(perm, 0, w)
        map_cov = map_cov.gather(1, lanes[..., None].expand(-1, -1, n * w)).gather(
            2, lanes[:, None, :].expand(-1, n * w, -1)
        )
        schedule = self._schedule(present, first_sorted, steps)
        sizes = schedule["sizes"]
        size0 = (first_sorted < 0).sum(1).amax().item() * w
        cov = (
            initial_cov,
            initial_cov.new_zeros(batch, d_r, size0),
            map_cov[:, :size0, :size0],
        )
        process_cov = self.process_noise.matrix()
        names = tuple(measurements)
        chols = {name: self.measurement_noise[name].cholesky() for name in names}
        order = [name for name in self.sensors if name in measurements]
        gated_names = [name for name in order if name in self.active_gates()]

        def step(
            t: int, carry: tuple[Tensor, ...], inputs: tuple[Tensor, ...]
        ) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
            mean, lms, first, *p = carry
            process_cov, controls, *rest = inputs
            chols = dict(zip(names, rest[: len(names)]))
            measurements = dict(zip(names, rest[len(names) :]))
            mean, p = self._predict(mean, p, process_cov, controls[:, t], dt)
            ll = controls.new_zeros(batch)
            nis = controls.new_zeros(batch)
            count = controls.new_zeros(batch)
            rejected = {
                name: torch.zeros_like(measurements[name][:, t, :, 0], dtype=torch.bool)
                for name in gated_names
            }
            for name in order:
                z = measurements[name][:, t]
                used = schedule["used"][name][:, t]
                kept = schedule["kept"][name][t]
                if kept:
                    try:
                        mean, lms, p, terms = self._update(
                            name, mean, lms, first, p, z, used, kept, chols[name]
                        )
                    except FilterDivergenceError as err:
                        raise err.at(sensor=name) from None
                    ll, nis, count = ll + terms[0], nis + terms[1], count + terms[2]
                    if name in rejected:
                        rejected[name] = terms[3]
                if name in self.mapping_sensors and schedule["new_kept"][name][t]:
                    p = _grow(p, sizes[t] * w)
                    new = schedule["new"][name][:, t]
                    index = _order(new, schedule["new_kept"][name][t])
                    new = torch.gather(new, 1, index)
                    # Padding blocks (missing: NaN) are lifted from 0 and discarded, so that
                    # no NaN reaches a gradient through torch.where's other branch.
                    z_new = torch.where(new[..., None], gather_blocks(z, index), 0.0)
                    points, g_x, g_z = self.sensors[name].lift(mean, z_new)
                    lms, first, p = _initialise(
                        lms, first, p, index, new, points, g_x, g_z, chols[name]
                    )
            blocks = _diagonal_blocks(p[2], w)
            blocks = torch.cat((blocks, blocks.new_zeros(batch, n - blocks.shape[1], w, w)), 1)
            out = (mean, p[0], lms, blocks, ll, nis, count, *rejected.values())
            return (mean, lms, first, *p), out

        carry = (initial_mean, landmarks, landmarks, *cov)
        carry, outs = scan(
            step,
            carry,
            steps,
            self.checkpoint_every,
            inputs=(process_cov, controls, *chols.values(), *measurements.values()),
            leaves=(*self.parameters(), *self.buffers()),
        )
        mean, robot_cov, lms, lm_cov, ll, nis, count, *rejected = outs
        back = torch.argsort(perm, dim=1)
        rejected = {
            name: _permute_blocks(r, back, dim=2) if name in self.mapping_sensors else r
            for name, r in zip(gated_names, rejected)
        }
        used = {
            name: _permute_blocks(u, back, dim=2) if name in self.mapping_sensors else u
            for name, u in schedule["used"].items()
        }
        for name, r in rejected.items():
            used[name] = used[name] & ~r
        time = torch.arange(steps, device=controls.device)[None, :, None]
        p_rr, p_rm, p_mm = _grow(carry[3:], n * w)
        final = torch.cat((torch.cat((p_rr, p_rm), -1), torch.cat((p_rm.mT, p_mm), -1)), 1)
        rows = torch.cat(
            (torch.arange(d_r, device=perm.device).expand(batch, -1), _slot_rows(back, d_r, w)), 1
        )
        final = final.gather(1, rows[..., None].expand(-1, -1, self.joint_dim))
        final = final.gather(2, rows[:, None, :].expand(-1, self.joint_dim, -1))
        return SlamResult(
            mean=mean,
            cov=robot_cov,
            log_likelihood=ll,
            nis=nis,
            count=count,
            masks=used,
            gated=rejected,
            landmarks=_permute_blocks(lms, back, dim=2),
            landmark_cov=_permute_blocks(lm_cov, back, dim=2),
            landmark_active=first_seen[:, None, :] <= time,
            final_cov=final,
        )

    def _first_seen(self, present: dict[str, Tensor], active0: Tensor, steps: int) -> Tensor:
        """The step at which each slot becomes active, ``(B, N)`` long: −1 for a slot
        active at step −1, ``steps + 1`` for one never seen by a mapping sensor."""
        never = steps + 1
        first_seen = torch.where(active0, -1, never).to(torch.long)
        for name in self.mapping_sensors:
            if name in present:
                seen = present[name]
                when = torch.where(seen.any(1), seen.to(torch.int8).argmax(1), never)
                first_seen = torch.minimum(first_seen, when)
        return first_seen

    def _schedule(self, present: dict[str, Tensor], first_seen: Tensor, steps: int) -> dict:
        """Decide from the masks, once, which blocks update and which slots initialise.

        A slot becomes active at its first observation by any mapping sensor (the first
        one in the filter's order initialises it); a mapping sensor's block updates from
        the step after that. The sizes per step (the most blocks any sample uses, the
        most slots any sample has active) are read to the host here, so the time loop has
        fixed shapes and no host synchronisation.

        Args:
            present: sensor → ``(B, T, K)`` measured blocks (mapping sensors' in slot
                order).
            first_seen: ``(B, N)`` (in slot order) from :meth:`_first_seen`.
            steps: T.
        """
        batch, n = first_seen.shape
        time = torch.arange(steps, device=first_seen.device)[None, :, None]
        new, claimed = {}, torch.zeros(batch, steps, n, dtype=torch.bool, device=time.device)
        for name in self.mapping_sensors:
            if name in present:
                new[name] = present[name] & (time == first_seen[:, None, :]) & ~claimed
                claimed = claimed | new[name]
        used = {}
        for name, seen in present.items():
            used[name] = seen & (time > first_seen[:, None, :]) if name in new else seen
        kept = {name: u.sum(-1).amax(0).tolist() for name, u in used.items()}
        new_kept = {name: u.sum(-1).amax(0).tolist() for name, u in new.items()}
        sizes = (first_seen[:, None, :] <= time).sum(-1).amax(0).tolist()
        return {"used": used, "kept": kept, "new": new, "new_kept": new_kept, "sizes": sizes}

    def _predict(
        self,
        mean: Tensor,
        cov: Sequence[Tensor],
        process_cov: Tensor,
        control: Tensor,
        dt: float,
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        """Step 1: the robot moves, the landmarks stay: P_mm is not touched."""
        p_rr, p_rm, p_mm = cov
        nxt, jac = self.motion.jacobian(mean, control, dt)
        nxt = self.motion.state_space.normalize(nxt)
        return nxt, (symmetrize(jac @ p_rr @ jac.mT + process_cov), jac @ p_rm, p_mm)

    def _update(
        self,
        name: str,
        mean: Tensor,
        landmarks: Tensor,
        first: Tensor,
        cov: Sequence[Tensor],
        measurement: Tensor,
        used: Tensor,
        kept: int,
        noise_chol: Tensor,
    ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor], tuple[Tensor, ...]]:
        """Step 2 for one sensor: its ``kept`` most-used blocks of this step (those a
        gate rejects are left out).

        Returns:
            ``(mean, landmarks, (P_rr, P_rm, P_mm), (log p(y), NIS, count, gated (B, K)))``.
        """
        model = self.sensors[name]
        index = _order(used, kept)
        used = torch.gather(used, 1, index)
        z = gather_blocks(measurement, index)
        jac_m, cols = None, None
        if name in self.mapping_sensors:
            pred, jac, jac_m, valid = model.measure(mean, gather_blocks(landmarks, index))
            if self.first_estimate_jacobians:
                _, jac, jac_m, _ = model.measure(mean, gather_blocks(first, index))
            cols = _blocks_of(index, self.landmark_dim)
        else:
            pred, jac, valid = model.predict(mean, index if model.num_landmarks > 1 else None)
        use = used & valid
        gated = torch.zeros_like(use)
        root_w = use.to(mean.dtype)
        trimmed = None
        if name in self.active_gates():
            s_blocks = _block_innovation_cov(cov, jac, jac_m, cols, noise_chol)
            d2 = block_mahalanobis(s_blocks, pred, z, use, model)
            if self.gate_statistics[name] == "leave_one_out":
                d2 = _leave_one_out(cov, jac, jac_m, cols, pred, z, use, model, noise_chol, d2)
            use, root_w, gated, trimmed = apply_gate(
                use, d2, s_blocks, self.active_gates()[name], self.gate_modes[name]
            )
        weight = use.to(mean.dtype)
        z = torch.where(use[..., None], z, pred.detach())
        innov = model.measurement_space.local(pred, z) * weight[..., None]
        delta_r, delta_m, cov, nis, logdet = _structured_update(
            cov, jac, jac_m, cols, innov * root_w[..., None], root_w, noise_chol
        )
        space = self.motion.state_space
        mean = space.normalize(space.retract(mean, delta_r))
        moved = delta_m.reshape(landmarks.shape[0], -1, landmarks.shape[-1])
        rest = landmarks[:, moved.shape[1] :]
        landmarks = torch.cat((landmarks[:, : moved.shape[1]] + moved, rest), 1)
        count = weight.sum(-1) * innov.shape[-1]
        ll = -0.5 * (nis + logdet + count * math.log(2.0 * math.pi))
        if trimmed is not None:
            ll = ll + trimmed
        gated = _scatter_blocks(gated, index, measurement.shape[1])
        return mean, landmarks, cov, (ll, nis, count, gated)


@torch.no_grad()
def _leave_one_out(
    cov: Sequence[Tensor],
    jac_robot: Tensor,
    jac_landmark: Tensor | None,
    cols: Tensor | None,
    pred: Tensor,
    measurement: Tensor,
    used: Tensor,
    model: ObservationModel,
    noise_chol: Tensor,
    predicted: Tensor,
) -> Tensor:
    """Each block's d² against the structured update by the step's other blocks
    (:func:`~torchekf.filter.leave_one_out_mahalanobis`; arguments as
    :func:`_structured_update`, ``predicted`` the prior d²)."""
    weight = used.to(pred.dtype)
    z = torch.where(used[..., None], measurement, pred)
    y = model.measurement_space.local(pred, z) * weight[..., None]
    delta_r, delta_m, post, _, _ = _structured_update(
        tuple(cov), jac_robot, jac_landmark, cols, y, weight, noise_chol
    )
    residual = y - torch.einsum("bkmd,bd->bkm", jac_robot, delta_r)
    if jac_landmark is not None:
        moved = torch.gather(delta_m, 1, cols).reshape(*used.shape, jac_landmark.shape[-1])
        residual = residual - torch.einsum("bkmw,bkw->bkm", jac_landmark, moved)
    s_post = _block_innovation_cov(post, jac_robot, jac_landmark, cols, noise_chol)
    r = noise_chol @ noise_chol.mT
    # H P⁺ Hᵀ + R from the helper, so C = R − H P⁺ Hᵀ = 2R − that.
    return leave_one_out_mahalanobis(residual, 2.0 * r - s_post, used, predicted)


def _block_innovation_cov(
    cov: Sequence[Tensor],
    jac_robot: Tensor,
    jac_landmark: Tensor | None,
    cols: Tensor | None,
    noise_chol: Tensor,
) -> Tensor:
    """Each block's own S_i = H_i P H_iᵀ + R, with H_i = [H_r,i, H_m,i] on the robot's
    and the block's landmark columns, ``(B, K, m, m)`` (arguments as
    :func:`_structured_update`)."""
    p_rr, p_rm, p_mm = cov
    s = jac_robot @ p_rr[:, None] @ jac_robot.mT
    if jac_landmark is not None:
        batch, k, _, width = jac_landmark.shape
        d_r, size = p_rr.shape[-1], p_mm.shape[-1]
        p_rm_k = torch.gather(p_rm, 2, cols[:, None, :].expand(-1, d_r, -1))
        p_rm_k = p_rm_k.reshape(batch, d_r, k, width).permute(0, 2, 1, 3)
        rows = torch.gather(p_mm, 1, cols[..., None].expand(-1, -1, size))
        own = torch.gather(
            rows.reshape(batch, k, width, size),
            3,
            cols.reshape(batch, k, 1, width).expand(-1, -1, width, -1),
        )
        cross = jac_robot @ p_rm_k @ jac_landmark.mT
        s = s + cross + cross.mT + jac_landmark @ own @ jac_landmark.mT
    return s + noise_chol @ noise_chol.mT


def _diagonal_blocks(p_mm: Tensor, width: int) -> Tensor:
    """The landmarks' own covariances, ``(B, A, w, w)``, of P_mm ``(B, A w, A w)``."""
    batch, count = p_mm.shape[0], p_mm.shape[-1] // width
    blocks = p_mm.reshape(batch, count, width, count, width)
    return torch.diagonal(blocks, dim1=1, dim2=3).permute(0, 3, 1, 2)


def slam_version(known: ExtendedKalmanFilter, like: EKFSLAM) -> tuple[EKFSLAM, Tensor]:
    """The SLAM filter of a known-map filter (e.g. the truth of a simulation): its models
    and values, with ``like``'s mapping sensors built without their map and ``like``'s
    options. Compares a learned SLAM filter with the true parameters, mapping alike.

    Args:
        known: a filter whose sensors named like ``like``'s mapping sensors have maps.
        like: the SLAM filter to mirror.

    Returns:
        ``(the SLAM filter, the true map (N, w) of the first mapping sensor)``.
    """
    from torchekf.spec import build_filter, filter_spec

    spec = filter_spec(known)
    truth = None
    for name in like.mapping_sensors:
        model = known.sensors[name]
        if getattr(model, "landmarks", None) is None or model.num_landmarks != like.num_slots:
            raise ValueError(
                f"sensor {name!r} of the known-map filter needs a map of {like.num_slots} "
                "landmarks to mirror the SLAM filter"
            )
        if truth is None:
            truth = model.landmarks[:, : like.landmark_dim]
        spec["sensors"][name]["model"].update(landmarks=None, num_landmarks=like.num_slots)
    spec["slam"] = {"first_estimate_jacobians": like.first_estimate_jacobians}
    spec["checkpoint_every"] = like.checkpoint_every
    return build_filter(spec, dtype=known.process_noise.std().dtype), truth
