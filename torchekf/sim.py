"""Batched, seeded simulation of trajectories and measurements from a filter's own models.

For each sequence b and step t = 0..T−1 (the EKF time convention):

    x_t = f(x_{t−1}, u_t) ⊕ L_Q ε_t,            ε_t ~ N(0, I)      (x_{−1} the initial state)
    z_{t,k} = h_k(x_t) ⊕ L_R η_{t,k},           η_{t,k} ~ N(0, I)
    mask_{t,k} = visible_k(x_t) and (t mod rate = 0)

The filter's prior is x̂_{−1} = x_{−1} ⊕ σ₀ ⊙ ξ with P_{−1} = diag(σ₀²), so the prior is
consistent with the truth. Missing measurements are NaN and masked.

The true initial state x_{−1} of :func:`simulate_from_spec` is drawn in one of two forms:

* ``initial_state: {low, high}`` — uniform in a box of *ambient* coordinates (n values
  each); right for vector states and the planar (x, y, θ) models.
* ``initial_state: {mean, spread}`` — x_{−1} = retract(mean, δ), δ ~ U(−spread, spread):
  ``mean`` is one point of the state space (n ambient values, e.g. the 12 entries
  [R | p] of an SE(3) pose) and ``spread`` the d tangent half-widths (≥ 0). Right for
  manifold states (SE(3), SO(3), quaternions), where a box of ambient values is no
  valid state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from torchekf.filter import ExtendedKalmanFilter, check_dt
from torchekf.lie_spaces import rotation_blocks
from torchekf.spec import ConfigError, build_filter, check_keys

__all__ = ["smooth_controls", "simulate", "simulate_from_spec"]


def smooth_controls(
    num_sequences: int,
    num_steps: int,
    dt: float,
    mean,
    amplitude,
    period=(3.0, 20.0),
    *,
    generator: torch.Generator,
    num_sines: int = 3,
) -> Tensor:
    """Random smooth controls: a mean plus sums of sinusoids with random periods and phases.

    u_{t,j} = mean_j + amplitude_j / √S · Σ_s sin(2π t τ / P_s + φ_s),
    P_s ~ U(period), φ_s ~ U(0, 2π), independently per sequence and component.

    Args:
        num_sequences: B. num_steps: T. dt: τ.
        mean: ``(du,)``. amplitude: ``(du,)``.
        period: (min, max) period in seconds.
        generator: the random generator.
        num_sines: S.

    Returns:
        ``(B, T, du)``.
    """
    mean_t = torch.as_tensor(mean, dtype=torch.float64)
    amp_t = torch.as_tensor(amplitude, dtype=torch.float64)
    if mean_t.ndim != 1 or amp_t.shape != mean_t.shape:
        raise ValueError(
            f"controls.mean and controls.amplitude must be vectors of one length, got "
            f"{tuple(mean_t.shape)} and {tuple(amp_t.shape)}"
        )
    lo, hi = float(period[0]), float(period[1])
    if not 0 < lo <= hi:
        raise ValueError(f"controls.period must be (min, max) with 0 < min <= max, got {period!r}")
    du = mean_t.numel()
    shape = (num_sequences, 1, du, num_sines)
    periods = lo + (hi - lo) * torch.rand(shape, generator=generator, dtype=torch.float64)
    phases = 2 * math.pi * torch.rand(shape, generator=generator, dtype=torch.float64)
    time = (torch.arange(num_steps, dtype=torch.float64) * dt)[None, :, None, None]
    waves = torch.sin(2 * math.pi * time / periods + phases).sum(-1) / math.sqrt(num_sines)
    return (mean_t + amp_t * waves).to(torch.get_default_dtype())


@torch.no_grad()
def simulate(
    ekf: ExtendedKalmanFilter,
    controls: Tensor,
    initial_state: Tensor,
    initial_std: Tensor,
    dt: float,
    *,
    generator: torch.Generator,
    rates: Mapping[str, int] | None = None,
    outliers: Mapping[str, tuple[float, float]] | None = None,
) -> dict[str, Tensor]:
    """Simulate ground truth and measurements with the models and noise of ``ekf``.

    With ``outliers`` a fraction f of a sensor's measured blocks are outliers: a jump of
    s standard deviations in a random direction on top of the noise,
    z = h(x) ⊕ L_R (η + s u) with u a random unit vector (d² ≈ s² against R alone),
    drawn from a generator of their own (the rest of the data does not change).

    Args:
        ekf: the filter whose models and (true) noise generate the data.
        controls: ``(B, T, du)``.
        initial_state: true x_{−1}, ``(B, n)``.
        initial_std: σ₀ of the prior, ``(d,)``.
        dt: τ.
        generator: the random generator.
        rates: sensor name → k: the sensor measures at steps t with t mod k = 0.
        outliers: sensor name → (fraction f, size s in standard deviations).

    Returns:
        A dict in the npz data format: ``controls``, ``states`` (B, T, n),
        ``initial_mean`` (B, n), ``initial_cov`` (B, d, d), ``dt``, per sensor
        ``meas_<name>`` (B, T, K, m) and ``mask_<name>`` (B, T, K), and for a sensor with
        outliers ``outlier_<name>`` (B, T, K), true where a block is one.
    """
    dt = check_dt(dt)
    rates = dict(rates or {})
    outliers = dict(outliers or {})
    for label, names in (("rates", rates), ("outliers", outliers)):
        unknown = set(names) - set(ekf.sensors)
        if unknown:
            raise ValueError(f"{label} names unknown sensor(s) {sorted(unknown)}")
    for name, (fraction, size) in outliers.items():
        if not (0.0 <= float(fraction) <= 1.0 and float(size) >= 0.0):
            raise ValueError(
                f"outliers[{name!r}] needs a fraction in [0, 1] and a size >= 0, "
                f"got {fraction!r}, {size!r}"
            )
    jumps = torch.Generator().manual_seed(generator.initial_seed() + 7919)
    dtype = controls.dtype
    space = ekf.motion.state_space
    batch, steps = controls.shape[:2]
    d = space.tangent_dim
    initial_std = torch.as_tensor(initial_std, dtype=dtype)
    if initial_std.shape != (d,) or (initial_std <= 0).any():
        raise ValueError(f"initial_std must be {d} values > 0, got {initial_std.tolist()}")

    def noise(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=generator, dtype=torch.float64).to(dtype)

    chol_q = ekf.process_noise.cholesky()
    chol_r = {name: ekf.measurement_noise[name].cholesky() for name in ekf.sensors}
    state = initial_state
    states = []
    meas: dict[str, list[Tensor]] = {name: [] for name in ekf.sensors}
    masks: dict[str, list[Tensor]] = {name: [] for name in ekf.sensors}
    wild: dict[str, list[Tensor]] = {name: [] for name in outliers}
    for t in range(steps):
        state = space.retract(ekf.motion(state, controls[:, t], dt), noise(batch, d) @ chol_q.mT)
        states.append(state)
        for name, model in ekf.sensors.items():
            clean = model(state)
            k, m = clean.shape[-2:]
            z = model.measurement_space.retract(clean, noise(batch, k, m) @ chol_r[name].mT)
            mask = model.visible(state)
            if t % rates.get(name, 1) != 0:
                mask = torch.zeros_like(mask)
            if name in outliers:
                fraction, size = outliers[name]
                hit = mask & (
                    torch.rand(mask.shape, generator=jumps, dtype=torch.float64) < fraction
                )
                u = torch.randn(batch, k, m, generator=jumps, dtype=torch.float64).to(dtype)
                jump = float(size) * torch.nn.functional.normalize(u, dim=-1) @ chol_r[name].mT
                z = torch.where(hit[..., None], model.measurement_space.retract(z, jump), z)
                wild[name].append(hit)
            meas[name].append(torch.where(mask[..., None], z, torch.full_like(z, math.nan)))
            masks[name].append(mask)
    prior_mean = space.retract(initial_state, noise(batch, d) * initial_std)
    out = {
        "controls": controls,
        "states": torch.stack(states, 1),
        "initial_mean": prior_mean,
        "initial_cov": torch.diag_embed(initial_std**2).expand(batch, d, d).clone(),
        "dt": torch.tensor(dt, dtype=dtype),
    }
    for name in ekf.sensors:
        out[f"meas_{name}"] = torch.stack(meas[name], 1)
        out[f"mask_{name}"] = torch.stack(masks[name], 1)
    for name, hits in wild.items():
        out[f"outlier_{name}"] = torch.stack(hits, 1)
    return out


SIMULATION_KEYS = {
    "num_sequences",
    "num_steps",
    "dt",
    "seed",
    "filter",
    "controls",
    "initial_state",
    "initial_std",
    "rates",
    "outliers",
}


def _initial_states(
    init: Mapping[str, Any], ekf: ExtendedKalmanFilter, batch: int, gen: torch.Generator
) -> Tensor:
    """True initial states ``(B, n)`` (float64) from ``{low, high}`` or ``{mean, spread}``."""
    n = ekf.state_dim
    if "low" in init:
        low = torch.as_tensor(init["low"], dtype=torch.float64)
        high = torch.as_tensor(init["high"], dtype=torch.float64)
        if low.shape != (n,) or high.shape != (n,) or (high < low).any():
            raise ConfigError(f"simulation.initial_state needs low <= high with {n} values each")
        unit = torch.rand(batch, n, generator=gen, dtype=torch.float64)
        return low + (high - low) * unit
    space = ekf.motion.state_space
    d = space.tangent_dim
    try:
        mean = torch.as_tensor(init["mean"], dtype=torch.float64)
        spread = torch.as_tensor(init["spread"], dtype=torch.float64)
    except (TypeError, ValueError) as err:
        raise ConfigError(
            f"simulation.initial_state: mean and spread must be numbers: {err}"
        ) from err
    if mean.shape != (n,) or not torch.isfinite(mean).all():
        raise ConfigError(
            f"simulation.initial_state.mean must be one point of the state space: {n} "
            f"finite (ambient) values, got shape {tuple(mean.shape)}"
        )
    if spread.shape != (d,) or not torch.isfinite(spread).all() or (spread < 0).any():
        raise ConfigError(
            f"simulation.initial_state.spread must be {d} tangent half-widths >= 0, got "
            f"shape {tuple(spread.shape)}"
        )
    # normalize keeps a reflection (an orthonormal block with det −1): its determinant
    # is tested on its own.
    proper = all(bool(torch.linalg.det(r) > 0) for r in rotation_blocks(space, mean))
    if not proper or not torch.allclose(space.normalize(mean[None])[0], mean, atol=1e-6):
        raise ConfigError(
            "simulation.initial_state.mean is not a valid point of the state space (e.g. a "
            "rotation block that is not orthonormal, or a reflection: det < 0)"
        )
    unit = torch.rand(batch, d, generator=gen, dtype=torch.float64)
    delta = spread * (2 * unit - 1)
    return space.retract(mean.expand(batch, n), delta)


def simulate_from_spec(
    spec: Mapping[str, Any],
    *,
    seed: int | None = None,
    num_sequences: int | None = None,
    base_dir=None,
) -> tuple[dict[str, Tensor], ExtendedKalmanFilter]:
    """Simulate a data set from a simulation spec.

    The spec has keys ``num_sequences``, ``num_steps``, ``dt``, ``seed``, ``filter`` (the
    true filter spec), ``controls`` (``mean``, ``amplitude``, ``period``),
    ``initial_state`` (``{low, high}``: the true initial state is uniform in that box of
    ambient coordinates; or ``{mean, spread}``: x_{−1} = retract(mean, δ) with δ uniform
    in ±spread in the tangent space, see the module docstring), ``initial_std`` (σ₀ of the
    filter's prior) and optional ``rates`` and ``outliers`` (sensor → ``{fraction,
    scale}``, see :func:`simulate`).

    Args:
        spec: the simulation spec.
        seed: overrides ``spec['seed']`` (e.g. a held-out set).
        num_sequences: overrides ``spec['num_sequences']``.
        base_dir: directory for relative paths in the filter spec.

    Returns:
        ``(data, true_filter)`` with ``data`` as from :func:`simulate`.
    """
    spec = dict(spec)
    required = {
        "num_sequences",
        "num_steps",
        "dt",
        "filter",
        "controls",
        "initial_state",
        "initial_std",
    }
    check_keys(spec, "simulation", SIMULATION_KEYS, required)
    ctrl = spec["controls"]
    check_keys(ctrl, "simulation.controls", {"mean", "amplitude", "period"}, {"mean", "amplitude"})
    init = spec["initial_state"]
    if isinstance(init, dict) and ("mean" in init or "spread" in init):
        check_keys(init, "simulation.initial_state", {"mean", "spread"}, {"mean", "spread"})
    else:
        check_keys(init, "simulation.initial_state", {"low", "high"}, {"low", "high"})
    try:
        dt = check_dt(spec["dt"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"simulation.dt: {err}") from err
    batch = int(num_sequences if num_sequences is not None else spec["num_sequences"])
    steps = int(spec["num_steps"])
    if batch < 1 or steps < 1:
        raise ConfigError(
            f"simulation needs num_sequences >= 1 and num_steps >= 1, got {batch}, {steps}"
        )
    gen = torch.Generator().manual_seed(int(seed if seed is not None else spec.get("seed", 0)))
    ekf = build_filter(spec["filter"], base_dir)
    controls = smooth_controls(
        batch,
        steps,
        dt,
        ctrl["mean"],
        ctrl["amplitude"],
        ctrl.get("period", (3.0, 20.0)),
        generator=gen,
    )
    if controls.shape[-1] != ekf.motion.control_dim:
        raise ConfigError(
            f"simulation.controls.mean has {controls.shape[-1]} entries, the motion model "
            f"takes {ekf.motion.control_dim} controls"
        )
    x0 = _initial_states(init, ekf, batch, gen).to(controls.dtype)
    outliers = spec.get("outliers") or {}
    for name, entry in outliers.items():
        check_keys(
            entry, f"simulation.outliers.{name}", {"fraction", "scale"}, {"fraction", "scale"}
        )
    data = simulate(
        ekf,
        controls,
        x0,
        spec["initial_std"],
        dt,
        generator=gen,
        rates=spec.get("rates"),
        outliers={n: (e["fraction"], e["scale"]) for n, e in outliers.items()},
    )
    return data, ekf
