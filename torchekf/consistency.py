"""Filter consistency: NIS per sensor and NEES against their χ² intervals.

Under a consistent filter (the models and the noise are right) the innovation of each
update, y ~ N(0, S), gives a normalised innovation squared NIS = yᵀS⁻¹y ~ χ²(M) with M
the number of measured scalars, and the innovations are independent over time and over
sequences. Hence, per sensor,

* **overall**: Σ_{b,t} NIS_bt ~ χ²(Σ_{b,t} M_bt); the test passes when the sum lies in
  the two-sided interval [q_{α/2}, q_{1−α/2}] of that distribution, α = 1 − level;
* **over time**: at each step t, Σ_b NIS_bt ~ χ²(N_t), N_t = Σ_b M_bt. The plotted
  statistic is the time-resolved ratio r_t = Σ_b NIS_bt / N_t with its band
  [q_{α/2}(N_t), q_{1−α/2}(N_t)] / N_t. The number of steps outside their band is
  Binomial(T', α) (T' = steps with N_t > 0); the test passes when it does not exceed the
  level-quantile of that binomial.

A filter with its own unroll (a subclass that overrides ``forward``, e.g. EKF-SLAM) is
tested on the NIS its ``forward`` returns, summed over sensors (``NIS[a+b]``).

With ground-truth states, NEES_bt = eᵀP⁻¹e (e = local(x̂, x), d = tangent dimension) is
χ²(d) per sequence and step, but the errors of one sequence are correlated over time, so
only the per-step test across sequences is exact: Σ_b NEES_bt ~ χ²(B d). NEES is tested
over time (as above); its overall value Σ NEES / (B T d) is reported, not tested.

Every test is at the same stated level; with several tests the chance that at least one
fails for a consistent filter is larger than α.

χ² quantiles come from :func:`chi2_quantile` (bisection on the regularised incomplete
gamma function, no SciPy).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchekf.chi2 import chi2_cdf, chi2_quantile
from torchekf.filter import ExtendedKalmanFilter, check_dt, predict, update

__all__ = [
    "chi2_cdf",
    "chi2_quantile",
    "binomial_quantile",
    "SensorRun",
    "run_per_sensor",
    "TestResult",
    "ConsistencyReport",
    "check_consistency",
    "format_consistency",
]


def binomial_quantile(n: int, prob: float, level: float) -> int:
    """The smallest k with P(X ≤ k) ≥ level for X ~ Binomial(n, prob) (exact sum)."""
    total = 0.0
    for k in range(n + 1):
        log_pmf = (
            math.lgamma(n + 1)
            - math.lgamma(k + 1)
            - math.lgamma(n - k + 1)
            + k * math.log(prob)
            + (n - k) * math.log1p(-prob)
        )
        total += math.exp(log_pmf)
        if total >= level:
            return k
    return n


@dataclass
class SensorRun:
    """A filter run with the NIS kept per sensor.

    Attributes:
        mean: filtered means ``(B, T, n)``.
        cov: filtered covariances ``(B, T, d, d)``.
        nis: sensor → NIS of its update per step ``(B, T)`` (0 where nothing was used).
        count: sensor → measured scalars used per step ``(B, T)``.
    """

    mean: Tensor
    cov: Tensor
    nis: dict[str, Tensor]
    count: dict[str, Tensor]


@torch.no_grad()
def run_per_sensor(
    ekf: ExtendedKalmanFilter,
    controls: Tensor,
    measurements: Mapping[str, Tensor],
    initial_mean: Tensor,
    initial_cov: Tensor,
    dt: float,
    masks: Mapping[str, Tensor] | None = None,
) -> SensorRun:
    """Run ``ekf`` like its ``forward`` (same predict / update calls, same sensor order),
    keeping each sensor's NIS and count apart (``forward`` sums them over sensors).

    Args:
        ekf: the filter.
        controls: ``(B, T, du)``.
        measurements: sensor → ``(B, T, K, m)``.
        initial_mean: ``(B, n)``.
        initial_cov: ``(B, d, d)``.
        dt: step length in seconds.
        masks: sensor → bool ``(B, T, K)``.

    Returns:
        :class:`SensorRun`.
    """
    dt = check_dt(dt)
    ekf.validate_inputs(controls, measurements, initial_mean, initial_cov, masks)
    masks = masks or {}
    process_cov = ekf.process_noise.matrix()
    chols = {name: ekf.measurement_noise[name].cholesky() for name in measurements}
    schedules = ekf.update_schedule(measurements, masks, tuple(measurements))
    mean, cov = initial_mean, initial_cov
    means, covs = [], []
    nis: dict[str, list[Tensor]] = {name: [] for name in measurements}
    count: dict[str, list[Tensor]] = {name: [] for name in measurements}
    for t in range(controls.shape[1]):
        mean, cov = predict(mean, cov, ekf.motion, process_cov, controls[:, t], dt)
        for name, z in measurements.items():
            mask = masks[name][:, t] if name in masks else None
            plan = schedules[name]
            res = update(
                mean,
                cov,
                ekf.sensors[name],
                chols[name],
                z[:, t],
                mask,
                return_innovation_cov=False,
                num_kept=plan.kept[t],
                blocks=plan.blocks[t],
                live=plan.live[t],
                block_measurements=plan.rows[t],
            )
            mean, cov = res.mean, res.cov
            nis[name].append(res.nis)
            count[name].append(res.count)
        means.append(mean)
        covs.append(cov)
    return SensorRun(
        mean=torch.stack(means, 1),
        cov=torch.stack(covs, 1),
        nis={n: torch.stack(v, 1) for n, v in nis.items()},
        count={n: torch.stack(v, 1) for n, v in count.items()},
    )


@dataclass
class TestResult:
    """One χ² test: overall and over time.

    Attributes:
        name: ``NIS[<sensor>]`` or ``NEES``.
        ratio: overall Σ statistic / Σ dof (1 for a consistent filter).
        dof: Σ dof of the overall sum.
        interval: the overall sum's two-sided interval, divided by ``dof`` (a ratio band).
        overall_pass: the overall sum lies in its interval (None: not tested, NEES).
        step_ratio: r_t per step ``(T,)`` (NaN where nothing was measured).
        step_low, step_high: r_t's band per step ``(T,)``.
        steps_outside: steps with r_t outside its band.
        steps_tested: steps with a measurement.
        steps_allowed: the binomial limit on ``steps_outside``.
        time_pass: ``steps_outside <= steps_allowed``.
    """

    name: str
    ratio: float
    dof: float
    interval: tuple[float, float] | None
    overall_pass: bool | None
    step_ratio: Tensor
    step_low: Tensor
    step_high: Tensor
    steps_outside: int
    steps_tested: int
    steps_allowed: int
    time_pass: bool

    @property
    def passed(self) -> bool:
        return self.time_pass and self.overall_pass is not False


@dataclass
class ConsistencyReport:
    """All tests of :func:`check_consistency` at one level."""

    level: float
    tests: list[TestResult] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(t.passed for t in self.tests)


def _chi2_test(name: str, stat: Tensor, dof: Tensor, level: float, overall: bool) -> TestResult:
    """``stat``, ``dof`` ``(B, T)``: the sums over B per step are χ²(Σ_b dof)."""
    lo_p, hi_p = (1.0 - level) / 2, 1.0 - (1.0 - level) / 2
    stat, dof = stat.detach().double().cpu(), dof.detach().double().cpu()
    step_stat, step_dof = stat.sum(0), dof.sum(0)
    tested = step_dof > 0
    safe = torch.where(tested, step_dof, torch.ones_like(step_dof))
    nan = torch.full_like(step_dof, math.nan)
    step_ratio = torch.where(tested, step_stat / safe, nan)
    step_low = torch.where(tested, chi2_quantile(lo_p, safe) / safe, nan)
    step_high = torch.where(tested, chi2_quantile(hi_p, safe) / safe, nan)
    outside = tested & ((step_ratio < step_low) | (step_ratio > step_high))
    num_tested = int(tested.sum())
    if num_tested == 0:
        raise ValueError(f"{name}: no step has a measurement to test")
    allowed = binomial_quantile(num_tested, 1.0 - level, level)
    total, total_dof = float(stat.sum()), float(dof.sum())
    interval, overall_pass = None, None
    if overall:
        q_lo = float(chi2_quantile(lo_p, total_dof))
        q_hi = float(chi2_quantile(hi_p, total_dof))
        interval = (q_lo / total_dof, q_hi / total_dof)
        overall_pass = q_lo <= total <= q_hi
    return TestResult(
        name=name,
        ratio=total / total_dof,
        dof=total_dof,
        interval=interval,
        overall_pass=overall_pass,
        step_ratio=step_ratio,
        step_low=step_low,
        step_high=step_high,
        steps_outside=int(outside.sum()),
        steps_tested=num_tested,
        steps_allowed=allowed,
        time_pass=int(outside.sum()) <= allowed,
    )


def nees(ekf: ExtendedKalmanFilter, mean: Tensor, cov: Tensor, states: Tensor) -> Tensor:
    """NEES eᵀP⁻¹e, e = local(x̂, x). Args: mean, states ``(B, T, n)``, cov ``(B, T, d, d)``.
    Returns ``(B, T)``."""
    err = ekf.motion.state_space.local(mean, states)
    chol = torch.linalg.cholesky(cov)
    white = torch.linalg.solve_triangular(chol, err[..., None], upper=False)[..., 0]
    return white.pow(2).sum(-1)


@torch.no_grad()
def check_consistency(
    ekf: ExtendedKalmanFilter, data: Mapping[str, Tensor], level: float = 0.95
) -> ConsistencyReport:
    """NIS per sensor (overall and over time) and, with ``states``, NEES over time.

    Args:
        ekf: the filter.
        data: a data dict (:func:`torchekf.io.load_data`): ``controls`` ``(B, T, du)``,
            ``meas_<name>`` ``(B, T, K, m)``, ``mask_<name>``, ``initial_mean``,
            ``initial_cov``, ``dt``, optional ``states`` ``(B, T, n)``.
        level: the confidence level of every interval, in (0, 1).

    Returns:
        :class:`ConsistencyReport`.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    args = (
        data["controls"],
        {n: data[f"meas_{n}"] for n in sensors},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {n: data[f"mask_{n}"] for n in sensors if f"mask_{n}" in data},
    )
    if type(ekf).forward is ExtendedKalmanFilter.forward:
        run = run_per_sensor(ekf, *args)
    else:
        # A filter with its own unroll (EKF-SLAM): its summed NIS, one test for all sensors.
        result = ekf(*args, return_innovations=False)
        label = "+".join(sensors)
        run = SensorRun(result.mean, result.cov, {label: result.nis}, {label: result.count})
        sensors = [label]
    report = ConsistencyReport(level=level)
    for name in sensors:
        if float(run.count[name].sum()) == 0:
            continue
        report.tests.append(
            _chi2_test(f"NIS[{name}]", run.nis[name], run.count[name], level, overall=True)
        )
    if "states" in data:
        stat = nees(ekf, run.mean, run.cov, data["states"])
        dof = torch.full_like(stat, float(ekf.tangent_dim))
        report.tests.append(_chi2_test("NEES", stat, dof, level, overall=False))
    return report


def format_consistency(report: ConsistencyReport, title: str = "consistency") -> str:
    """A text table: test | ratio | interval | overall | steps outside / allowed | result."""
    pct = f"{100 * report.level:g} %"
    rows = [["test", "ratio", f"{pct} interval", "overall", "steps outside band", "result"]]
    for t in report.tests:
        interval = "-" if t.interval is None else f"[{t.interval[0]:.4f}, {t.interval[1]:.4f}]"
        overall = {None: "not tested", True: "pass", False: "FAIL"}[t.overall_pass]
        steps = f"{t.steps_outside}/{t.steps_tested} (≤ {t.steps_allowed})"
        rows.append(
            [t.name, f"{t.ratio:.4f}", interval, overall, steps, "pass" if t.passed else "FAIL"]
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    verdict = "PASS" if report.passed else "FAIL"
    head = f"{title}: {verdict} (two-sided χ² tests at the {pct} level; ratio 1 = consistent)"
    return "\n".join([head, *lines])
