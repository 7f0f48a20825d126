"""Benchmark: torchekf's batched EKF against filterpy's EKF on the same model and data.

Scenario: ``configs/diffdrive_camera.yaml`` with its *true* (simulation) filter, float64:
a differential-drive robot (x, y, θ) with a forward camera measuring pixel and depth
z = (u, v, Z) of 60 known landmarks. Both filters run the same equations on the same
simulated data; the script first checks that their filtered means and covariances agree
to 1e-8 and aborts otherwise.

The model, written out in numpy for filterpy (the equations of
``torchekf/models/diffdrive.py``, ``torchekf/frames.py`` and ``torchekf/models/camera.py``):

* motion, exact unicycle integration over τ with u = (v, ω), a = ωτ/2, ρ = τ v sinc a:

      f(x, u) = (x + ρ cos(θ + a),  y + ρ sin(θ + a),  wrap(θ + τω)),
      F = ∂f/∂x = [[1, 0, −ρ sin(θ + a)], [0, 1, ρ cos(θ + a)], [0, 0, 1]],
      x⁻ = f(x, u),  P⁻ = F P Fᵀ + Q      (Q in the tangent space, added after F P Fᵀ);

* camera, landmark m through the planar pose frame, the mount (the URDF extrinsic
  M = [A, b; 0, 1], p_s = M q) and the pinhole-depth projection (c = cos θ, s = sin θ):

      q = (c Δx + s Δy, −s Δx + c Δy, m_z),   Δ = m − (x, y),
      p_s = A q + b = (X, Y, Z),
      h = ((f_x X + γ Y)/Z + c_x,  f_y Y/Z + c_y,  Z),
      H = J_π A ∂q/∂(x, y, θ),
      J_π = [[f_x/Z, γ/Z, −(f_x X + γ Y)/Z²], [0, f_y/Z, −f_y Y/Z²], [0, 0, 1]],
      ∂q/∂(x, y, θ) = [[−c, −s, q_y], [s, −c, −q_x], [0, 0, 0]];

* update: at each step the landmarks that are measured (``mask_camera`` and a finite z,
  as torchekf's ``update``) and valid at x⁻ (Z > the minimum depth, as the camera's
  ``point_valid``) are stacked into one joint update with R = blockdiag(R_k) (filterpy:
  K = P Hᵀ S⁻¹, Joseph form), then θ is wrapped to (−π, π].

filterpy runs one ``ExtendedKalmanFilter`` per sequence in a Python loop over sequences
and steps, so its cost is linear in B: it is timed on min(B, 16) sequences (fewer for
long T) and reported as trajectory-steps/s. torchekf runs all B sequences at once, in a
worker subprocess per row so that the peak RSS is the row's own. Each torchekf row is
forward (``torch.no_grad``) or forward+backward (log-likelihood summed, ``backward``),
eager or with the filter's ``compile_step`` ("compiled" rows; the compilation is in the
warm-up run, whose time is reported too); filterpy has no gradients, so its forward
rate stands beside all of them. A row's ratio is that of the two filters' best times
over rounds that run one of each in turn; its ratio per round is the median over the
rounds of each round's own ratio (both runs in the same seconds of the machine, whose
speed drifts by more than 2 × between phases). The scaling ratio time(B = 4096) /
time(B = 1024) is given from those rows and, measured again with the two batch sizes
alternating in one worker process (the smaller run on the first 1024 of the larger run's
sequences), from the same minutes of the machine.

    python benchmarks/bench_filterpy.py [--quick] [--write] [--max-peak-gib 16]
        [--filterpy-sequences 16] [--check-sequences 4]

Needs the ``bench`` extra (``pip install -e .[bench]``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from bench_filter import machine_info, rss_mib
from camera_data import scenario_data, torchekf_run
from filterpy.kalman import ExtendedKalmanFilter as FilterpyEKF

from torchekf.filter import ExtendedKalmanFilter
from torchekf.io import run_on_data

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "RESULTS_filterpy.md"

BATCHES = (1, 64, 1024, 4096, 16384)
QUICK_BATCHES = (1, 64)
STEPS = 100
LONG_STEPS = (1000, 10000)
LONG_BATCHES = (1, 64)
TOLERANCE = 1e-8
# Rows with the filter's compile_step (torch.compile of the step); the compilation is in
# the warm-up run, reported beside the best time.
COMPILED = ", compiled"
COMPILED_BATCHES = (1, 64, 1024, 4096, 16384)
CHECK_STEPS = 200
# Rows with B·T or T at or above these run at least one round after the warm-up, smaller
# ones at least 3; then more rounds while the row's rounds have taken less than
# ROUNDS_SECONDS, up to MAX_ROUNDS (a best of more rounds is less at the mercy of the
# machine's slow minutes, for both filters alike).
SINGLE_RUN_SIZE = 1024 * 100
SINGLE_RUN_STEPS = 10000
ROUNDS_SECONDS = 6.0
MAX_ROUNDS = 15
# The scaling ratio's two batch sizes, run alternating in one process.
SCALING_BATCHES = (1024, 4096)
# The data arrays that filterpy_sequence takes, in its argument order.
FILTER_INPUTS = ("controls", "meas_camera", "mask_camera", "initial_mean", "initial_cov")


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to (−π, π] as torchekf does: π − ((π − a) mod 2π)."""
    return math.pi - np.mod(math.pi - angle, 2.0 * math.pi)


@dataclass
class CameraScenario:
    """The true filter of the scenario as numpy constants (module docstring).

    Attributes:
        dt: τ.
        process_cov: Q ``(3, 3)``.
        noise_cov: R of one landmark block ``(3, 3)``.
        landmarks: world points m_k ``(K, 3)``.
        intrinsics: (f_x, f_y, c_x, c_y, γ) ``(5,)``, γ the skew.
        rotation: A, the rotation of the extrinsic M (body → camera) ``(3, 3)``.
        offset: b, the translation of M ``(3,)``.
        min_depth: landmarks at Z ≤ min_depth at x⁻ are left out of the update.
    """

    dt: float
    process_cov: np.ndarray
    noise_cov: np.ndarray
    landmarks: np.ndarray
    intrinsics: np.ndarray
    rotation: np.ndarray
    offset: np.ndarray
    min_depth: float
    stacked_noise: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # blockdiag(R, …, R) for k = 0 … K blocks, built once.
        k = self.landmarks.shape[0]
        self.stacked_noise = [np.kron(np.eye(i), self.noise_cov) for i in range(k + 1)]

    @classmethod
    def from_filter(cls, ekf: ExtendedKalmanFilter, dt: float) -> CameraScenario:
        """Read the constants of a torchekf filter (differential drive, exact
        integration, velocity controls; one ``PinholeDepthCamera`` named ``camera``)."""
        motion = ekf.motion
        if (motion.integration, motion.control) != ("exact", "velocity"):
            raise ValueError(
                "the numpy model implements exact integration of velocity controls, got "
                f"integration={motion.integration!r}, control={motion.control!r}"
            )
        cam = ekf.sensors["camera"]
        extrinsic = cam.extrinsic.detach().double().numpy()

        def array(t: torch.Tensor) -> np.ndarray:
            return t.detach().double().numpy().copy()

        return cls(
            dt=dt,
            process_cov=array(ekf.process_noise.matrix()),
            noise_cov=array(ekf.measurement_noise["camera"].matrix()),
            landmarks=array(cam.landmarks),
            intrinsics=array(cam.intrinsics.values()),
            rotation=extrinsic[:3, :3].copy(),
            offset=extrinsic[:3, 3].copy(),
            min_depth=float(cam.depth_range[0]),
        )

    def motion(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x⁻ = f(x, u) and F = ∂f/∂x. Args: state ``(3, 1)``, control ``(2,)``.
        Returns ``(x⁻ (3, 1), F (3, 3))``."""
        x, y, theta = state[:, 0]
        v, omega = control
        half = 0.5 * omega * self.dt
        dist = self.dt * v * np.sinc(half / math.pi)
        c, s = math.cos(theta + half), math.sin(theta + half)
        nxt = np.array([[x + dist * c], [y + dist * s], [wrap_angle(theta + self.dt * omega)]])
        jac = np.array([[1.0, 0.0, -dist * s], [0.0, 1.0, dist * c], [0.0, 0.0, 1.0]])
        return nxt, jac

    def camera_points(self, state: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, ...]:
        """Camera-frame points p_s ``(k, 3)`` of the landmarks ``index`` ``(k,)`` and
        ∂q/∂(x, y, θ) ``(k, 3, 3)``, at the state ``(3, 1)``."""
        x, y, theta = state[:, 0]
        c, s = math.cos(theta), math.sin(theta)
        lm = self.landmarks[index]
        dx, dy = lm[:, 0] - x, lm[:, 1] - y
        qx, qy = c * dx + s * dy, -s * dx + c * dy
        points = np.stack((qx, qy, lm[:, 2]), -1) @ self.rotation.T + self.offset
        dq = np.zeros((index.size, 3, 3))
        dq[:, 0, :2] = -c, -s
        dq[:, 1, :2] = s, -c
        dq[:, 0, 2], dq[:, 1, 2] = qy, -qx
        return points, dq

    def usable(self, state: np.ndarray, meas: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Indices of the landmarks that enter the update at x⁻ ``(3, 1)``: measured
        (``mask`` ``(K,)`` and a finite z ``(K, 3)``) and at Z > ``min_depth``."""
        index = np.flatnonzero(mask & np.isfinite(meas).all(-1))
        points, _ = self.camera_points(state, index)
        return index[points[:, 2] > self.min_depth]

    def measure(self, state: np.ndarray, index: np.ndarray) -> np.ndarray:
        """h(x) of the landmarks ``index`` ``(k,)``, stacked ``(3k, 1)``."""
        points, _ = self.camera_points(state, index)
        fx, fy, cx, cy, skew = self.intrinsics
        px, py, pz = points.T
        z = np.stack(((fx * px + skew * py) / pz + cx, fy * py / pz + cy, pz), -1)
        return z.reshape(-1, 1)

    def jacobian(self, state: np.ndarray, index: np.ndarray) -> np.ndarray:
        """H = J_π A ∂q/∂(x, y, θ) of the landmarks ``index`` ``(k,)``, stacked ``(3k, 3)``."""
        points, dq = self.camera_points(state, index)
        fx, fy, _, _, skew = self.intrinsics
        px, py, pz = points.T
        inv = 1.0 / pz
        proj = np.zeros((index.size, 3, 3))
        proj[:, 0, 0], proj[:, 0, 1] = fx * inv, skew * inv
        proj[:, 0, 2] = -(fx * px + skew * py) * inv**2
        proj[:, 1, 1], proj[:, 1, 2] = fy * inv, -fy * py * inv**2
        proj[:, 2, 2] = 1.0
        return (proj @ self.rotation @ dq).reshape(-1, 3)


class DiffDriveEKF(FilterpyEKF):
    """filterpy's EKF with the nonlinear motion step: ``predict_x`` sets F = ∂f/∂x at the
    current x, then x = f(x, u); filterpy's ``predict`` then forms P = F P Fᵀ + Q."""

    def __init__(self, scenario: CameraScenario, mean: np.ndarray, cov: np.ndarray) -> None:
        super().__init__(dim_x=3, dim_z=3)  # dim_z is nominal: each update passes its R
        self.scenario = scenario
        self.x = mean.reshape(3, 1).copy()
        self.P = cov.copy()
        self.Q = scenario.process_cov

    def predict_x(self, u: np.ndarray) -> None:
        self.x, self.F = self.scenario.motion(self.x, u)


def filterpy_sequence(
    scenario: CameraScenario,
    controls: np.ndarray,
    meas: np.ndarray,
    mask: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    log_likelihood: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Filter one sequence with filterpy (module docstring).

    Args:
        scenario: the model.
        controls: u ``(T, 2)``. meas: z ``(T, K, 3)``. mask: ``(T, K)``.
        mean: x_{−1} ``(3,)``. cov: P_{−1} ``(3, 3)``.
        log_likelihood: also return log p(y_t) per step (filterpy's, from y and S).

    Returns:
        ``(means (T, 3), covs (T, 3, 3), log-likelihoods (T,) or None)``.
    """
    kf = DiffDriveEKF(scenario, mean, cov)
    steps = controls.shape[0]
    means, covs = np.empty((steps, 3)), np.empty((steps, 3, 3))
    lls = np.zeros(steps) if log_likelihood else None
    for t in range(steps):
        kf.predict(controls[t])
        index = scenario.usable(kf.x, meas[t], mask[t])
        if index.size:
            kf.update(
                meas[t, index].reshape(-1, 1),
                scenario.jacobian,
                scenario.measure,
                R=scenario.stacked_noise[index.size],
                args=(index,),
                hx_args=(index,),
            )
            kf.x[2, 0] = wrap_angle(kf.x[2, 0])
            if lls is not None:
                lls[t] = kf.log_likelihood
        means[t], covs[t] = kf.x[:, 0], kf.P
    return means, covs, lls


def filterpy_batch(
    scenario: CameraScenario, data: dict[str, torch.Tensor], count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Filter the first ``count`` sequences of ``data`` one by one with filterpy.

    Returns:
        ``(means (count, T, 3), covs (count, T, 3, 3))``.
    """
    arrays = {k: data[k][:count].numpy() for k in FILTER_INPUTS}
    out = [
        filterpy_sequence(scenario, *(arrays[k][i] for k in FILTER_INPUTS))[:2]
        for i in range(count)
    ]
    return np.stack([m for m, _ in out]), np.stack([c for _, c in out])


def check_agreement(batch: int, steps: int) -> dict[str, float]:
    """Run both filters on ``batch`` sequences and return the largest absolute
    differences of the filtered means (θ's difference wrapped), covariances and
    per-step log-likelihoods."""
    data, ekf = scenario_data(batch, steps)
    scenario = CameraScenario.from_filter(ekf, float(data["dt"]))
    with torch.no_grad():
        result = run_on_data(ekf, data, return_innovations=False)
    arrays = {k: data[k].numpy() for k in FILTER_INPUTS}
    mean_diff = cov_diff = ll_diff = 0.0
    for i in range(batch):
        means, covs, lls = filterpy_sequence(
            scenario, *(arrays[k][i] for k in FILTER_INPUTS), log_likelihood=True
        )
        delta = means - result.mean[i].numpy()
        delta[:, 2] = wrap_angle(delta[:, 2])
        mean_diff = max(mean_diff, float(np.abs(delta).max()))
        cov_diff = max(cov_diff, float(np.abs(covs - result.cov[i].numpy()).max()))
        ll_diff = max(ll_diff, float(np.abs(lls - result.log_likelihood[i].numpy()).max()))
    return {
        "sequences": batch,
        "steps": steps,
        "mean": mean_diff,
        "cov": cov_diff,
        "log_likelihood": ll_diff,
        "visible_per_step": float(data["mask_camera"].sum(-1).double().mean()),
    }


def peak_rss_mib() -> float:
    """Peak resident memory of this process (Linux VmHWM) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("/proc/self/status has no VmHWM line")


def reset_peak_rss() -> bool:
    """Reset the peak (VmHWM) to the current RSS (Linux ``/proc/self/clear_refs``), so
    that the simulator's transient memory does not count; returns whether it did."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def alternating_best_times(
    runs: tuple[Callable[[], object], Callable[[], object]], min_rounds: int
) -> tuple[tuple[float, float], float, list[tuple[float, float]]]:
    """``((best wall time of run 0, of run 1), wall time of run 0's warm-up call,
    [(run 0's time, run 1's) per round])``: a warm-up call of each, then rounds that call
    run 0 and run 1 in turn, so that both bests come from the same minutes of a machine
    whose speed drifts (the warm-up of a compiled filter includes its compilation): at
    least ``min_rounds``, then more while the rounds have taken less than
    ``ROUNDS_SECONDS``, at most ``MAX_ROUNDS``."""
    warm_ups = []
    for run in runs:
        start = time.perf_counter()
        run()
        warm_ups.append(time.perf_counter() - start)
    per_round: list[tuple[float, float]] = []
    began = time.perf_counter()
    while len(per_round) < min_rounds or (
        len(per_round) < MAX_ROUNDS and time.perf_counter() - began < ROUNDS_SECONDS
    ):
        times = []
        for run in runs:
            start = time.perf_counter()
            run()
            times.append(time.perf_counter() - start)
        per_round.append((times[0], times[1]))
    best = tuple(min(times) for times in zip(*per_round))
    return best, warm_ups[0], per_round


def measure(mode: str, batch: int, steps: int, filterpy_count: int, min_rounds: int) -> dict:
    """One row (in a worker process): torchekf on all ``batch`` sequences, then filterpy
    on the first ``filterpy_count`` of the same data."""
    data, ekf = scenario_data(batch, steps)
    scenario = CameraScenario.from_filter(ekf, float(data["dt"]))
    ekf.compile_step = mode.endswith(COMPILED)

    reset = reset_peak_rss()
    before = rss_mib()
    (seconds, fp_seconds), warm_up, per_round = alternating_best_times(
        (
            lambda: torchekf_run(ekf, data, mode),
            lambda: filterpy_batch(scenario, data, filterpy_count),
        ),
        min_rounds,
    )
    peak = peak_rss_mib()
    # Each round's ratio of rates: both filters in the same second of the machine.
    round_ratios = [batch * fp / (filterpy_count * t) for t, fp in per_round]
    return {
        "mode": mode,
        "batch": batch,
        "steps": steps,
        "seconds": seconds,
        "warm_up_seconds": warm_up,
        "rounds": len(per_round),
        "rate": batch * steps / seconds,
        "peak_rss_mib": peak,
        "rss_before_mib": before,
        "peak_reset": reset,
        "filterpy_sequences": filterpy_count,
        "filterpy_rate": filterpy_count * steps / fp_seconds,
        "round_ratio_median": statistics.median(round_ratios),
    }


def measure_scaling(mode: str) -> dict:
    """time(B = 4096) / time(B = 1024) at T = 100 for ``mode``, the two runs alternating
    in one process (in a worker): the B = 1024 run filters the first 1024 of the B = 4096
    run's sequences, so that both bests come from the same minutes (rows measured in
    separate processes minutes apart differ by the machine's drift, ±30 % here)."""
    small_batch, batch = SCALING_BATCHES
    data, ekf = scenario_data(batch, STEPS)
    small = {k: v[:small_batch] if v.dim() else v for k, v in data.items()}
    ekf.compile_step = mode.endswith(COMPILED)
    (large, little), _, per_round = alternating_best_times(
        (lambda: torchekf_run(ekf, data, mode), lambda: torchekf_run(ekf, small, mode)),
        min_rounds=3,
    )
    return {
        "mode": mode,
        "seconds": {str(batch): large, str(small_batch): little},
        "ratio": large / little,
        "rounds": len(per_round),
    }


def in_worker(args: list[str], what: str) -> dict:
    """This script run with ``args`` in a fresh subprocess (its own peak RSS and compile
    state); returns the JSON dict it prints last, or exits naming ``what`` failed."""
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"worker {what} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_scaling_worker(mode: str) -> dict:
    """:func:`measure_scaling` in a fresh subprocess; prints and returns it."""
    row = in_worker(["--scaling-worker", mode], f"scaling {mode}")
    small_batch, batch = SCALING_BATCHES
    print(
        f"scaling, {mode:26s} alternating: B={batch} {row['seconds'][str(batch)]:.3f} s, "
        f"B={small_batch} {row['seconds'][str(small_batch)]:.3f} s, ratio {row['ratio']:.2f} "
        f"({row['rounds']} rounds)",
        flush=True,
    )
    return row


def run_worker(mode: str, batch: int, steps: int, filterpy_count: int) -> dict:
    """Measure one row in a fresh subprocess and print it."""
    min_rounds = 1 if batch * steps >= SINGLE_RUN_SIZE or steps >= SINGLE_RUN_STEPS else 3
    sizes = [str(batch), str(steps), str(filterpy_count), str(min_rounds)]
    row = in_worker(["--worker", mode, *sizes], f"{mode} B={batch} T={steps}")
    print(
        f"{mode:26s} B={batch:5d} T={steps:5d}  torchekf {row['seconds']:8.3f} s "
        f"(warm-up {row['warm_up_seconds']:6.1f} s) "
        f"{row['rate']:10.0f} traj-steps/s, peak RSS {row['peak_rss_mib']:6.0f} MiB  |  "
        f"filterpy ({filterpy_count:2d} seq) {row['filterpy_rate']:7.0f} traj-steps/s  |  "
        f"ratio {row['rate'] / row['filterpy_rate']:7.2f} "
        f"(per round {row['round_ratio_median']:.2f})",
        flush=True,
    )
    return row


def estimated_peak(rows: list[dict], mode: str, batch: int, steps: int) -> float | None:
    """Peak RSS (MiB) at ``batch`` extrapolated linearly in B from the measured rows of
    the same mode and T with the smallest and the largest B below it (None if fewer
    than two)."""
    done = sorted(
        (r["batch"], r["peak_rss_mib"])
        for r in rows
        if r["mode"] == mode and r["steps"] == steps and "seconds" in r and r["batch"] < batch
    )
    if len(done) < 2:
        return None
    (b0, p0), (b1, p1) = done[0], done[-1]
    return p0 + (p1 - p0) * (batch - b0) / (b1 - b0)


def plan(quick: bool) -> list[tuple[str, int, int]]:
    """The (mode, B, T) rows, B ascending within each mode and T."""
    batches = QUICK_BATCHES if quick else BATCHES
    rows = [("forward", b, STEPS) for b in batches]
    if not quick:
        rows += [("forward", b, t) for t in LONG_STEPS for b in LONG_BATCHES]
    rows += [("forward+backward", b, STEPS) for b in batches]
    compiled = QUICK_BATCHES if quick else COMPILED_BATCHES
    rows += [("forward" + COMPILED, b, STEPS) for b in compiled]
    if not quick:
        rows += [("forward" + COMPILED, 1, t) for t in LONG_STEPS]
        rows += [("forward+backward" + COMPILED, b, STEPS) for b in (1024, 4096)]
    return rows


def scaling(rows: list[dict], mode: str) -> str:
    """time(B = 4096) / time(B = 1024) at T = 100 for ``mode`` (4.0 = linear in B)."""
    times = {r["batch"]: r.get("seconds") for r in rows if (r["mode"], r["steps"]) == (mode, STEPS)}
    if times.get(4096) is None or times.get(1024) is None:
        return "n/a (not measured)"
    return f"{times[4096] / times[1024]:.2f}"


def report(
    rows: list[dict],
    check: dict,
    command: str,
    limit_gib: float,
    filterpy_sequences: int,
    alternating: list[dict],
) -> str:
    """The results as Markdown."""
    info = machine_info()
    memory = (
        "the simulator's transient memory excluded (VmHWM reset before the warm-up)"
        if all(r.get("peak_reset", True) for r in rows)
        else "the simulator's transient memory included"
    )
    intro = (
        f"`{command}` — `configs/diffdrive_camera.yaml` with its true (simulation) filter: "
        "differential drive (exact integration) + pinhole-depth camera, 60 known landmarks, "
        f"{check['visible_per_step']:.2f} in view per step on average, float64. Both filters "
        "run the same model on the same simulated data. torchekf filters all B sequences at "
        "once (forward under `torch.no_grad`; forward+backward = log-likelihood summed and "
        "`backward()`). filterpy (`ExtendedKalmanFilter`, numpy, analytic Jacobians, one "
        "joint update per step with R block-diagonal) runs one filter per sequence in a "
        "Python loop; its cost is linear in B, so it is timed on the first "
        f"min(B, {filterpy_sequences}) sequences of the row's data (fewer for long T), "
        "and it has no gradients, so its "
        "forward rate stands beside both modes. Rates are trajectory-steps/s (B·T / time); "
        "ratio = torchekf rate / filterpy rate (> 1: torchekf is faster). After a warm-up "
        "run, rounds of one torchekf run and one filterpy run in turn (both bests from the "
        "same minutes of a machine whose speed drifts): at least 3 (1 at B·T ≥ "
        f"{SINGLE_RUN_SIZE} or T ≥ {SINGLE_RUN_STEPS}), then more while the rounds have "
        f"taken less than {ROUNDS_SECONDS:g} s, at most {MAX_ROUNDS}; the times are the "
        "best of the row's rounds, the ratio theirs; the ratio per round is that of one "
        "round's two runs (the same seconds of the machine), its median over the rounds. "
        "RSS before: the worker process with the data "
        "built, before the warm-up; peak RSS: its peak while both run (filterpy's "
        f"numpy arrays are small), data included, {memory}."
    )
    lines = [
        "# torchekf vs filterpy",
        "",
        textwrap.fill(intro, 88),
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
        f"({info['threads']} threads), numpy {np.__version__}, Python {info['python']}.",
        "",
        textwrap.fill(
            f"Correctness ({check['sequences']} sequences × {check['steps']} steps): max |Δ| "
            f"filtered mean {check['mean']:.1e}, covariance {check['cov']:.1e}, per-step "
            f"log-likelihood {check['log_likelihood']:.1e} (tolerance {TOLERANCE:.0e}).",
            88,
        ),
        "",
        "| mode | B | T | rounds | torchekf time (s) | warm-up (s) | torchekf traj-steps/s "
        "| RSS before (MiB) | peak RSS (MiB) | filterpy sequences | filterpy traj-steps/s "
        "| ratio | ratio per round, median |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        head = f"| {r['mode']} | {r['batch']} | {r['steps']} |"
        if "seconds" not in r:
            lines.append(
                f"{head} skipped: estimated peak {r['estimated_peak_mib'] / 1024:.1f} GiB "
                f"> {limit_gib:g} GiB | | | | | | | | | |"
            )
            continue
        lines.append(
            f"{head} {r['rounds']} | {r['seconds']:.3f} | {r['warm_up_seconds']:.1f} | "
            f"{r['rate']:.0f} | "
            f"{r['rss_before_mib']:.0f} | "
            f"{r['peak_rss_mib']:.0f} | "
            f"{r['filterpy_sequences']} | {r['filterpy_rate']:.0f} | "
            f"{r['rate'] / r['filterpy_rate']:.2f} | {r['round_ratio_median']:.2f} |"
        )
    lines += [
        "",
        "Scaling time(B = 4096) / time(B = 1024) at T = 100 (4.00 = linear in B): "
        f"forward {scaling(rows, 'forward')}, forward+backward "
        f"{scaling(rows, 'forward+backward')}; compiled: forward "
        f"{scaling(rows, 'forward' + COMPILED)}, forward+backward "
        f"{scaling(rows, 'forward+backward' + COMPILED)} (from the rows above, each measured "
        "in its own process).",
        "",
    ]
    if alternating:
        ratios = "; ".join(f"{r['mode']}: {r['ratio']:.2f}" for r in alternating)
        lines += [
            textwrap.fill(
                "The same ratio with the two batch sizes run alternating in one process "
                "(the B = 1024 run on the first 1024 of the B = 4096 run's sequences; "
                f"best of each): {ratios}.",
                88,
            ),
            "",
        ]
    lines += [
        textwrap.fill(
            "Compiled rows: the filter's `compile_step` (`torch.compile` of one time step); "
            "the warm-up run includes the compilation (with torch's on-disk compile cache "
            "cold or warm, as it was for the row).",
            88,
        ),
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="The full run is sized for about 15 minutes at most on 2 cores, --quick for one.",
    )
    parser.add_argument(
        "--quick", action="store_true", help="development run: B = 1, 64 and T = 100 only"
    )
    parser.add_argument(
        "--write",
        action="store_true",
        help=f"write the table to {RESULTS.relative_to(HERE.parent)}",
    )
    parser.add_argument(
        "--max-peak-gib",
        type=float,
        default=16.0,
        help="skip a row whose peak RSS, extrapolated linearly in B from the smaller rows, "
        "would exceed this (default 16)",
    )
    parser.add_argument(
        "--filterpy-sequences",
        type=int,
        default=16,
        help="filterpy runs min(B, this) sequences at T = 100, proportionally fewer "
        "(at least 1) for longer T (default 16)",
    )
    parser.add_argument(
        "--check-sequences",
        type=int,
        default=4,
        help=f"sequences (of {CHECK_STEPS} steps) of the correctness check (default 4)",
    )
    parser.add_argument(
        "--worker", nargs=5, metavar=("MODE", "B", "T", "N", "R"), help=argparse.SUPPRESS
    )
    parser.add_argument("--scaling-worker", metavar="MODE", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        mode, *sizes = args.worker
        print(json.dumps(measure(mode, *(int(s) for s in sizes))))
        return
    if args.scaling_worker:
        print(json.dumps(measure_scaling(args.scaling_worker)))
        return

    check = check_agreement(args.check_sequences, CHECK_STEPS)
    worst = max(check["mean"], check["cov"], check["log_likelihood"])
    print(
        f"correctness ({check['sequences']} sequences x {check['steps']} steps): max |diff| "
        f"mean {check['mean']:.2e}, cov {check['cov']:.2e}, "
        f"log-likelihood {check['log_likelihood']:.2e}",
        flush=True,
    )
    if not worst <= TOLERANCE:
        sys.exit(f"torchekf and filterpy disagree by {worst:.2e} > {TOLERANCE:.0e}: aborting")

    rows: list[dict] = []
    limit_mib = args.max_peak_gib * 1024
    for mode, batch, steps in plan(args.quick):
        estimate = estimated_peak(rows, mode, batch, steps)
        if estimate is not None and estimate > limit_mib:
            print(
                f"{mode:26s} B={batch:5d} T={steps:5d}  skipped: estimated peak "
                f"{estimate / 1024:.1f} GiB",
                flush=True,
            )
            rows.append(
                {"mode": mode, "batch": batch, "steps": steps, "estimated_peak_mib": estimate}
            )
            continue
        count = min(batch, max(1, args.filterpy_sequences * STEPS // steps))
        rows.append(run_worker(mode, batch, steps, count))

    alternating = []
    if not args.quick:
        modes = ("forward", "forward+backward")
        alternating = [run_scaling_worker(m) for m in (*modes, *(m + COMPILED for m in modes))]
    command = " ".join(["python benchmarks/bench_filterpy.py", *sys.argv[1:]])
    text = report(rows, check, command, args.max_peak_gib, args.filterpy_sequences, alternating)
    print()
    print(text)
    if args.write:
        RESULTS.write_text(text)


if __name__ == "__main__":
    main()
