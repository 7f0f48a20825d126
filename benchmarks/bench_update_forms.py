"""Benchmark: the two EKF update forms on the quadrotor_imu_gps scenario.

The true filter of ``configs/quadrotor_imu_gps.yaml`` (21-dimensional tangent state, a
6-scalar IMU update every step and a 3-scalar GPS update every 5th), T = 100 steps,
float64, B = 64 and 512; forward filtering and a forward+backward training step, with
``update_form="auto"`` (the covariance form here, K·m < d) and with the square-root
information form forced. Prints a table and, with --write, stores it in
benchmarks/RESULTS_update_forms.md together with machine information.

    python benchmarks/bench_update_forms.py [--batches 64 512] [--steps 100] [--write]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
import yaml
from bench_filter import machine_info

from torchekf.sim import simulate_from_spec

HERE = Path(__file__).resolve().parent
CONFIG = HERE.parent / "configs" / "quadrotor_imu_gps.yaml"


def measure(batch: int, steps: int, repeats: int) -> list[dict]:
    torch.set_default_dtype(torch.float64)
    sim = yaml.safe_load(CONFIG.read_text())["data"]["simulation"]
    sim = {**sim, "num_steps": steps}
    data, ekf = simulate_from_spec(sim, num_sequences=batch, base_dir=CONFIG.parent)
    args = (
        data["controls"],
        {name: data[f"meas_{name}"] for name in ekf.sensors},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {name: data[f"mask_{name}"] for name in ekf.sensors},
    )
    rows = []
    for form in ("auto", "information"):
        for mode in ("forward", "forward+backward"):

            def once(form=form, mode=mode) -> None:
                if mode == "forward":
                    with torch.no_grad():
                        ekf(*args, return_innovations=False, update_form=form)
                else:
                    ekf.zero_grad()
                    result = ekf(*args, return_innovations=False, update_form=form)
                    (-result.log_likelihood.sum() / (batch * steps)).backward()

            once()  # warm-up
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                once()
                times.append(time.perf_counter() - start)
            best = min(times)
            rows.append(
                {
                    "batch": batch,
                    "form": form,
                    "mode": mode,
                    "seconds": best,
                    "steps_per_second": batch * steps / best,
                }
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 512])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--write", action="store_true", help="write the results file")
    args = parser.parse_args()
    rows = [row for batch in args.batches for row in measure(batch, args.steps, args.repeats)]
    info = machine_info()
    lines = [
        "| B | update form | mode | time (s) | trajectory-steps / s |",
        "|---:|---|---|---:|---:|",
    ]
    for r in rows:
        form = "auto (covariance)" if r["form"] == "auto" else "information"
        lines.append(
            f"| {r['batch']} | {form} | {r['mode']} | {r['seconds']:.3f} | "
            f"{r['steps_per_second']:.0f} |"
        )
    table = "\n".join(lines)
    print(table)
    if args.write:
        text = (
            "# Benchmark: update forms\n\n"
            "`python benchmarks/bench_update_forms.py --write` — the true filter of "
            "`configs/quadrotor_imu_gps.yaml` (tangent dimension 21; IMU 6 scalars every "
            f"step, GPS 3 every 5th), T = {args.steps}, float64, best of {args.repeats} "
            "runs after a warm-up.\n\n"
            f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
            f"({info['threads']} threads), Python {info['python']}.\n\n" + table + "\n"
        )
        (HERE / "RESULTS_update_forms.md").write_text(text)


if __name__ == "__main__":
    main()
