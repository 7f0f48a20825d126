"""Benchmark: forward filtering and a forward+backward training step of the EKF.

Camera scenario (differential drive + pinhole-depth camera), T = 200 steps, 20 random
landmarks, float64, batch sizes B = 1, 256, 4096. Each (B, mode) runs in a fresh
subprocess so that its peak memory is its own. Prints a table and, with --write,
stores it in benchmarks/RESULTS.md together with machine information.

    python benchmarks/bench_filter.py [--batches 1 256 4096] [--steps 200] [--write]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def measure(batch: int, steps: int, mode: str, repeats: int) -> dict:
    import torch

    from torchekf.extrinsics import EXAMPLE_URDF, extrinsic_from_urdf
    from torchekf.filter import ExtendedKalmanFilter
    from torchekf.models import DifferentialDrive, PinholeDepthCamera, PinholeIntrinsics
    from torchekf.noise import DiagonalCovariance
    from torchekf.sim import simulate, smooth_controls
    from torchekf.spec import random_landmarks

    torch.set_default_dtype(torch.float64)
    cam = PinholeDepthCamera(
        random_landmarks(20, [-8.0, -8.0, 0.0], [8.0, 8.0, 2.0], seed=1),
        PinholeIntrinsics(525.0, 520.0, 320.0, 240.0),
        extrinsic_from_urdf(EXAMPLE_URDF, "base_link", "camera_optical_link"),
        depth_range=(0.2, 10.0),
    )
    ekf = ExtendedKalmanFilter(
        DifferentialDrive(),
        DiagonalCovariance([0.02, 0.02, 0.01]),
        {"camera": cam},
        {"camera": DiagonalCovariance([1.5, 1.5, 0.05])},
    )
    gen = torch.Generator().manual_seed(0)
    controls = smooth_controls(batch, steps, 0.1, [1.0, 0.2], [0.3, 0.3], generator=gen)
    x0 = (torch.rand(batch, 3, generator=gen) - 0.5) * torch.tensor([4.0, 4.0, 6.28])
    data = simulate(ekf, controls, x0, torch.tensor([0.1, 0.1, 0.05]), 0.1, generator=gen)
    args = (
        data["controls"],
        {"camera": data["meas_camera"]},
        data["initial_mean"],
        data["initial_cov"],
        0.1,
        {"camera": data["mask_camera"]},
    )

    def once() -> None:
        if mode == "forward":
            with torch.no_grad():
                ekf(*args, return_innovations=False)
        else:
            ekf.zero_grad()
            result = ekf(*args, return_innovations=False)
            (-result.log_likelihood.sum() / (batch * steps)).backward()

    once()  # warm-up
    base = rss_mib()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        once()
        times.append(time.perf_counter() - start)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    best = min(times)
    return {
        "batch": batch,
        "mode": mode,
        "seconds": best,
        "steps_per_second": batch * steps / best,
        "peak_rss_mib": peak,
        "rss_before_mib": base,
        "visible_per_step": float(data["mask_camera"].sum(-1).float().mean()),
        "threads": torch.get_num_threads(),
    }


def machine_info() -> dict:
    import torch

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256, 4096])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--write", action="store_true", help="write benchmarks/RESULTS.md")
    parser.add_argument("--worker", nargs=2, metavar=("BATCH", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        repeats = args.repeats if int(args.worker[0]) < 4096 else 1
        print(json.dumps(measure(int(args.worker[0]), args.steps, args.worker[1], repeats)))
        return
    rows = []
    for batch in args.batches:
        for mode in ("forward", "forward+backward"):
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--worker",
                    str(batch),
                    mode,
                    "--steps",
                    str(args.steps),
                    "--repeats",
                    str(args.repeats),
                ],
                capture_output=True,
                text=True,
                check=True,
            )
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(
                f"B={batch:5d} {mode:17s} {row['seconds']:8.3f} s  "
                f"{row['steps_per_second']:10.0f} traj-steps/s  "
                f"peak RSS {row['peak_rss_mib']:7.0f} MiB"
            )
    info = machine_info()
    lines = [
        "# Benchmark results",
        "",
        "`python benchmarks/bench_filter.py --write` — camera scenario (differential drive +",
        f"pinhole-depth camera), T = {args.steps} steps, 20 landmarks, float64; best of",
        f"{args.repeats} runs (1 run at B = 4096) after a warm-up; peak RSS of the worker",
        "process (data and autograd graph included).",
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
        f"({info['threads']} threads), Python {info['python']}.",
        "",
        "| B | mode | time (s) | trajectory-steps / s | µs per trajectory-step | peak RSS (MiB) |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        per = 1e6 / r["steps_per_second"]
        lines.append(
            f"| {r['batch']} | {r['mode']} | {r['seconds']:.3f} | {r['steps_per_second']:.0f} | "
            f"{per:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    lines.append("")
    lines.append(f"Mean landmarks in view per step: {rows[-1]['visible_per_step']:.2f}.")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        (HERE / "RESULTS.md").write_text(text)


if __name__ == "__main__":
    main()
