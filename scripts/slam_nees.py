"""Consistency of EKF-SLAM: the robot pose NEES over Monte-Carlo runs with the true
parameters, against its χ² bounds, with and without first-estimate Jacobians.

For run i and step t, ε_{i,t} = e_{i,t}ᵀ P_{i,t}⁻¹ e_{i,t} with e = local(x̂, x) the
robot's error (d_r = 3 for a planar pose). For a consistent filter the average over M
runs, ε̄_t = (1/M) Σ_i ε_{i,t}, satisfies M ε̄_t ~ χ²(M d_r): the two-sided 95 % band is
[χ²_{0.025}(M d_r), χ²_{0.975}(M d_r)] / M. EKF-SLAM is known to grow over-confident
(ε̄ above the band) as its linearisation errors enter the landmark estimates; the
first-estimates variant evaluates each landmark's Jacobians at its first estimate.

    python scripts/slam_nees.py [--config configs/diffdrive_camera_slam.yaml] [--runs 64]
        [--steps 200]

Prints, per variant, the mean NEES over the run, the fraction of steps inside the band,
the NEES over the last quarter of the run, and the filter's map error (the known-map
EKF's NEES beside them as the consistent baseline).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
import yaml

from torchekf.io import run_on_data
from torchekf.sim import simulate_from_spec
from torchekf.slam import slam_version

ROOT = Path(__file__).resolve().parents[1]


def chi2_quantile(p: float, dof: int) -> float:
    """Wilson–Hilferty: χ²_p(k) ≈ k (1 − 2/(9k) + z_p √(2/(9k)))³ (accurate for k ≳ 30)."""
    z = math.sqrt(2.0) * torch.special.erfinv(torch.tensor(2.0 * p - 1.0)).item()
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def nees(ekf, data) -> torch.Tensor:
    """ε_{i,t} ``(M, T)`` of the robot state."""
    with torch.no_grad():
        result = run_on_data(ekf, data)
    err = ekf.motion.state_space.local(result.mean, data["states"])
    white = torch.linalg.solve(result.cov, err[..., None])[..., 0]
    return (err * white).sum(-1), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "diffdrive_camera_slam.yaml"))
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    config_path = Path(args.config)
    config = yaml.safe_load(config_path.read_text())
    sim = dict(config["data"]["simulation"], num_sequences=args.runs, num_steps=args.steps)
    data, known = simulate_from_spec(sim, seed=args.seed, base_dir=config_path.parent)
    spec = config["model"]["filter"]
    from torchekf.spec import build_filter

    like = build_filter(spec, base_dir=config_path.parent)
    dof = known.tangent_dim
    low = chi2_quantile(0.025, args.runs * dof) / args.runs
    high = chi2_quantile(0.975, args.runs * dof) / args.runs
    print(
        f"{args.runs} runs × {args.steps} steps, robot d = {dof}: 95 % band of the mean NEES "
        f"[{low:.3f}, {high:.3f}] (expected {dof})"
    )
    variants = [("known map (EKF)", known, None)]
    for fej in (False, True):
        like.first_estimate_jacobians = fej
        slam, truth = slam_version(known, like)
        variants.append((f"EKF-SLAM{' + first-estimate Jacobians' if fej else ''}", slam, truth))
    for label, ekf, truth in variants:
        eps, result = nees(ekf, data)
        mean = eps.mean(0)
        inside = ((mean >= low) & (mean <= high)).float().mean().item()
        tail = mean[-max(1, args.steps // 4) :].mean().item()
        line = (
            f"{label:40s} mean NEES {mean.mean().item():6.3f}  last quarter {tail:6.3f}  "
            f"steps inside the band {100 * inside:5.1f} %"
        )
        if truth is not None:
            active = result.landmark_active[:, -1]
            err = (result.landmarks[:, -1] - truth)[active].norm(dim=-1)
            line += f"  map RMSE {err.pow(2).mean().sqrt().item():.3f} m"
        print(line)


if __name__ == "__main__":
    main()
