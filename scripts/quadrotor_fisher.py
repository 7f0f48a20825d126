"""Standard errors of the learned σ of ``quadrotor_imu_gps`` from an outer-product-of-
gradients (OPG) Fisher estimate at the truth (README, "The other scenarios").

The config's training data (512 sequences × 100 steps, seed 0) is split into G groups of
S sequences (default 32 × 16). Let s_g be the gradient of group g's innovation
log-likelihood with respect to θ = the log σ that training learns (every Q entry not in
``process_noise.fixed``, every R entry), at the true values. The groups are independent
and E[s_g] = 0 there, so I = Σ_g s_g s_gᵀ estimates the Fisher information of the whole
data set and √(I⁻¹)_ii the standard error of the maximum-likelihood θ_i: the relative
standard error of σ_i (σ = σ_min + exp(s), times (σ − σ_min)/σ ≈ 1).

    python scripts/quadrotor_fisher.py [--groups 32] [--group-size 16] [--num-steps 100]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
import yaml

from torchekf.filter import ExtendedKalmanFilter
from torchekf.noise import DiagonalCovariance
from torchekf.sim import simulate_from_spec

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quadrotor_imu_gps.yaml"


def learned_noise(ekf: ExtendedKalmanFilter) -> list[tuple[str, DiagonalCovariance, list[int]]]:
    """(report prefix, covariance, indices it learns) for Q and every R, with entry names."""
    parts = [("Q", ekf.process_noise, list(ekf.motion.tangent_names))]
    parts += [
        (f"R.{name}", ekf.measurement_noise[name], list(ekf.sensors[name].measurement_names))
        for name in ekf.sensors
    ]
    out = []
    for prefix, cov, names in parts:
        if not isinstance(cov, DiagonalCovariance):
            raise TypeError(f"{prefix}: this script handles diagonal covariances only")
        out.append((prefix, cov, [(i, names[i]) for i in range(cov.dim) if i not in cov.fixed]))
    return out


def group_scores(
    ekf: ExtendedKalmanFilter, data: dict[str, torch.Tensor], groups: int, size: int
) -> torch.Tensor:
    """s_g for every group, ``(G, p)``, in the order of :func:`learned_noise`."""
    noise = learned_noise(ekf)
    scores = []
    for g in range(groups):
        part = slice(g * size, (g + 1) * size)
        result = ekf(
            data["controls"][part],
            {name: data[f"meas_{name}"][part] for name in ekf.sensors},
            data["initial_mean"][part],
            data["initial_cov"][part],
            float(data["dt"]),
            {name: data[f"mask_{name}"][part] for name in ekf.sensors},
            return_innovations=False,
        )
        grads = torch.autograd.grad(
            result.log_likelihood.sum(), [cov.log_std for _, cov, _ in noise]
        )
        scores.append(
            torch.cat([grad[[i for i, _ in kept]] for grad, (_, _, kept) in zip(grads, noise)])
        )
    return torch.stack(scores)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--groups", type=int, default=32, help="G")
    parser.add_argument("--group-size", type=int, default=16, help="S sequences per group")
    parser.add_argument("--num-steps", type=int, default=None, help="override T (default 100)")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    sim = yaml.safe_load(CONFIG.read_text())["data"]["simulation"]
    if args.num_steps is not None:
        sim["num_steps"] = args.num_steps
    start = time.perf_counter()
    data, ekf = simulate_from_spec(
        sim, num_sequences=args.groups * args.group_size, base_dir=CONFIG.parent
    )
    scores = group_scores(ekf, data, args.groups, args.group_size)
    if args.groups <= scores.shape[1]:
        # Σ_g s_g s_gᵀ has rank ≤ G: it needs more groups than parameters to be invertible.
        raise SystemExit(f"--groups must exceed the {scores.shape[1]} learned parameters")
    fisher = scores.T @ scores
    cov = torch.cholesky_inverse(torch.linalg.cholesky(fisher))
    se_log = cov.diagonal().sqrt()
    print(
        f"OPG Fisher at the truth of {CONFIG.name}: {args.groups} groups × "
        f"{args.group_size} sequences × {sim['num_steps']} steps "
        f"({time.perf_counter() - start:.0f} s)"
    )
    print("| parameter | true σ | standard error |")
    print("|---|---:|---:|")
    rows, j = [], 0
    for prefix, cov_module, kept in learned_noise(ekf):
        std = cov_module.std().detach()
        for i, name in kept:
            # d log σ = (σ − σ_min)/σ · ds.
            rel = se_log[j] * (std[i] - cov_module.min_std) / std[i]
            rows.append((prefix, rel.item()))
            print(f"| {prefix}.std[{name}] | {std[i]:.4g} | {100 * rel:.2f} % |")
            j += 1
    for prefix in dict.fromkeys(p for p, _ in rows):
        values = [100 * r for p, r in rows if p == prefix]
        print(f"{prefix}: standard errors {min(values):.2f}–{max(values):.2f} %")


if __name__ == "__main__":
    main()
