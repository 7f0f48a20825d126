"""Benchmark: forward filtering and a forward+backward training step of the EKF.

Camera scenario (differential drive + pinhole-depth camera), T = 200 steps, 20 random
landmarks, float64, batch sizes B = 1, 256, 4096; modes: forward (no autograd),
forward+backward, forward+backward with the checkpointed unroll (``checkpoint_every``
= c, default 20 ≈ √T; with and without ``return_freed_memory``), and forward and
forward+backward in float32. A last row trains one long sequence batch (B = 64, T = 10 000,
checkpointed every 100 steps). Each (B, T, mode) runs in a fresh subprocess so that its
peak memory is its own. Rows minutes apart see this machine at different speeds, so the
time ratio of the checkpointed to the plain step at the largest B is also measured in one
process, the two alternating (best of 3 each). Prints a table and, with --write, stores
it in benchmarks/RESULTS.md together with machine information.

    python benchmarks/bench_filter.py [--batches 1 256 4096] [--steps 200]
        [--checkpoint-every 20] [--long 64 10000 100] [--write]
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


# Worker mode → the table's label.
MODES = {
    "forward": "forward",
    "forward+backward": "forward+backward",
    "checkpointed": "forward+backward, checkpointed",
    "checkpointed-heap": "forward+backward, checkpointed, glibc's heap kept",
    "forward-float32": "forward, float32",
    "forward+backward-float32": "forward+backward, float32",
}


def scenario(batch: int, steps: int, every: int | None):
    """The camera filter (checkpointed every ``every`` steps, None: plain) and the
    arguments of its forward on ``batch`` simulated sequences of ``steps`` steps, in
    torch's default dtype."""
    import torch

    from torchekf.extrinsics import EXAMPLE_URDF, extrinsic_from_urdf
    from torchekf.filter import ExtendedKalmanFilter
    from torchekf.models import DifferentialDrive, PinholeDepthCamera, PinholeIntrinsics
    from torchekf.noise import DiagonalCovariance
    from torchekf.sim import simulate, smooth_controls
    from torchekf.spec import random_landmarks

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
        checkpoint_every=every,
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
    return ekf, args, data


def training_step(ekf, args, batch: int, steps: int) -> None:
    """One forward+backward of the mean negative log-likelihood."""
    ekf.zero_grad()
    result = ekf(*args, return_innovations=False)
    (-result.log_likelihood.sum() / (batch * steps)).backward()


def measure(batch: int, steps: int, mode: str, repeats: int, every: int | None) -> dict:
    import torch

    from torchekf.memory import return_freed_memory

    checkpointed = mode.startswith("checkpointed")
    if mode == "checkpointed":
        return_freed_memory()  # as training does for a checkpointed unroll (torchekf.memory)
    torch.set_default_dtype(torch.float32 if mode.endswith("float32") else torch.float64)
    ekf, args, data = scenario(batch, steps, every if checkpointed else None)

    def once() -> None:
        if mode in ("forward", "forward-float32"):
            with torch.no_grad():
                ekf(*args, return_innovations=False)
        else:
            training_step(ekf, args, batch, steps)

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
        "steps": steps,
        "mode": MODES[mode],
        "checkpoint_every": every if checkpointed else None,
        "seconds": best,
        "steps_per_second": batch * steps / best,
        "peak_rss_mib": peak,
        "rss_before_mib": base,
        "visible_per_step": float(data["mask_camera"].sum(-1).float().mean()),
        "threads": torch.get_num_threads(),
    }


def measure_alternating(batch: int, steps: int, every: int, repeats: int) -> dict:
    """Best times of the plain and the checkpointed training step, run alternately in one
    process after a warm-up of each (glibc's heap kept for both: no
    ``return_freed_memory``, which would slow the plain step too)."""
    import torch

    torch.set_default_dtype(torch.float64)
    ekf, args, _ = scenario(batch, steps, None)
    times: dict[int | None, list[float]] = {None: [], every: []}
    for round_ in range(repeats + 1):
        for chunk in times:
            ekf.checkpoint_every = chunk
            start = time.perf_counter()
            training_step(ekf, args, batch, steps)
            if round_:  # round 0 is the warm-up
                times[chunk].append(time.perf_counter() - start)
    plain, checkpointed = min(times[None]), min(times[every])
    return {"plain": plain, "checkpointed": checkpointed, "ratio": checkpointed / plain}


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


def run_worker(batch: int, steps: int, mode: str, repeats: int, every: int) -> dict:
    command = [sys.executable, __file__, "--worker", str(batch), str(steps), mode]
    command += ["--repeats", str(repeats), "--checkpoint-every", str(every)]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    print(
        f"B={batch:5d} T={steps:5d} {row['mode']:31s} {row['seconds']:8.3f} s  "
        f"{row['steps_per_second']:10.0f} traj-steps/s  "
        f"peak RSS {row['peak_rss_mib']:7.0f} MiB",
        flush=True,
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256, 4096])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--checkpoint-every", type=int, default=20)
    parser.add_argument(
        "--long", type=int, nargs=3, default=[64, 10000, 100], metavar=("B", "T", "C")
    )
    parser.add_argument("--write", action="store_true", help="write benchmarks/RESULTS.md")
    parser.add_argument("--worker", nargs=3, metavar=("B", "T", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        batch, steps, mode = int(args.worker[0]), int(args.worker[1]), args.worker[2]
        if mode == "alternating":
            row = measure_alternating(batch, steps, args.checkpoint_every, args.repeats)
            print(json.dumps(row))
            return
        repeats = args.repeats if batch * steps < 4096 * 200 else 1
        print(json.dumps(measure(batch, steps, mode, repeats, args.checkpoint_every)))
        return
    rows = []
    for batch in args.batches:
        for mode in MODES:
            rows.append(run_worker(batch, args.steps, mode, args.repeats, args.checkpoint_every))
    long_batch, long_steps, long_every = args.long
    rows.append(run_worker(long_batch, long_steps, "checkpointed", 1, long_every))
    largest = max(args.batches)
    command = [sys.executable, __file__, "--worker", str(largest), str(args.steps)]
    command += ["alternating", "--repeats", str(args.repeats)]
    command += ["--checkpoint-every", str(args.checkpoint_every)]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    pair = json.loads(out.stdout.strip().splitlines()[-1])
    print(
        f"B={largest:5d} T={args.steps:5d} alternating: plain {pair['plain']:.3f} s, "
        f"checkpointed {pair['checkpointed']:.3f} s, ratio {pair['ratio']:.2f}",
        flush=True,
    )
    plain_row, ckpt_row = (
        next(r for r in rows if r["batch"] == largest and r["mode"] == MODES[m])
        for m in ("forward+backward", "checkpointed")
    )
    info = machine_info()
    lines = [
        "# Benchmark results",
        "",
        "`python benchmarks/bench_filter.py --write` — camera scenario (differential drive +",
        "pinhole-depth camera), 20 landmarks, float64 unless marked; best of",
        f"{args.repeats} runs (1 run at B·T ≥ 4096 · 200) after a warm-up; peak RSS of the",
        "worker process (data and autograd graph included). c = the checkpointed unroll's",
        "chunk length (`checkpoint_every`); the checkpointed rows run with",
        "`torchekf.memory.return_freed_memory()`, as training does for a checkpointed unroll,",
        'except the row marked "glibc\'s heap kept" (the same run without it).',
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
        f"({info['threads']} threads), Python {info['python']}.",
        "",
        "| B | T | mode | c | time (s) | trajectory-steps / s | µs per trajectory-step "
        "| peak RSS (MiB) |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        per = 1e6 / r["steps_per_second"]
        every = r["checkpoint_every"] or "–"
        lines.append(
            f"| {r['batch']} | {r['steps']} | {r['mode']} | {every} | {r['seconds']:.3f} | "
            f"{r['steps_per_second']:.0f} | {per:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    lines.append("")
    lines.append(f"Mean landmarks in view per step: {rows[0]['visible_per_step']:.2f}.")
    lines.append("")
    lines.append(
        f"Checkpointed (c = {args.checkpoint_every}) / plain training step at B = {largest}, "
        f"T = {args.steps}, the two alternating in one process (best of {args.repeats} each, "
        f"glibc's heap kept): {pair['checkpointed']:.3f} s / {pair['plain']:.3f} s = "
        f"**{pair['ratio']:.2f} ×** (the rows above, minutes apart: "
        f"{ckpt_row['seconds'] / plain_row['seconds']:.2f} ×)."
    )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        (HERE / "RESULTS.md").write_text(text)


if __name__ == "__main__":
    main()
