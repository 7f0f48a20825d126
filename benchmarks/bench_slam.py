"""Benchmark: EKF-SLAM forward filtering and a forward+backward training step.

The camera SLAM scenario (``configs/diffdrive_camera_slam.yaml``: differential drive +
pinhole-depth camera, the landmarks unknown to the filter) with N = 20 and 60 landmarks
in the same 24 m × 24 m area, T = 200 steps, float64, B = 1, 64, 256. Forward+backward
runs with a checkpointed unroll (``checkpoint_every`` = 20) and without one. Each
(N, B, mode) runs in a fresh subprocess so that its peak memory is its own. Prints a
table and, with --write, stores it in benchmarks/RESULTS_slam.md with machine
information.

    python benchmarks/bench_slam.py [--landmarks 20 60] [--batches 1 64 256] [--write]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONFIG = HERE.parent / "configs" / "diffdrive_camera_slam.yaml"
CHECKPOINT_EVERY = 20  # ≈ √T at T = 200 (of the order of the memory-optimal chunk)
MODES = ("forward", f"forward+backward (checkpoint {CHECKPOINT_EVERY})", "forward+backward")


def measure(num: int, batch: int, steps: int, mode: str, repeats: int) -> dict:
    import torch
    import yaml

    from torchekf.memory import return_freed_memory
    from torchekf.sim import simulate_from_spec
    from torchekf.spec import build_filter

    if "checkpoint" in mode:
        return_freed_memory()  # as training does for a checkpointed unroll (torchekf.memory)
    torch.set_default_dtype(torch.float64)
    config = yaml.safe_load(CONFIG.read_text())
    sim = config["data"]["simulation"]
    sim.update(num_sequences=batch, num_steps=steps)
    sim["filter"]["sensors"]["camera"]["model"]["landmarks"]["random"]["num"] = num
    spec = config["model"]["filter"]
    spec["sensors"]["camera"]["model"]["num_landmarks"] = num
    spec["checkpoint_every"] = CHECKPOINT_EVERY if "checkpoint" in mode else None
    data, _ = simulate_from_spec(sim, base_dir=CONFIG.parent)
    slam = build_filter(spec, base_dir=CONFIG.parent)
    args = (
        data["controls"],
        {"camera": data["meas_camera"]},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {"camera": data["mask_camera"]},
    )

    def once() -> None:
        if mode == "forward":
            with torch.no_grad():
                slam(*args)
        else:
            slam.zero_grad()
            (-slam(*args).log_likelihood.mean()).backward()

    once()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        once()
        times.append(time.perf_counter() - start)
    with torch.no_grad():
        result = slam(*args)
    best = min(times)
    return {
        "landmarks": num,
        "batch": batch,
        "mode": mode,
        "seconds": best,
        "steps_per_second": batch * steps / best,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "active_at_end": float(result.landmark_active[:, -1].sum(-1).float().mean()),
        "visible_per_step": float(data["mask_camera"].sum(-1).float().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--landmarks", type=int, nargs="+", default=[20, 60])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--write", action="store_true", help="write benchmarks/RESULTS_slam.md")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        num, batch, mode = int(args.worker[0]), int(args.worker[1]), args.worker[2]
        print(json.dumps(measure(num, batch, args.steps, mode, args.repeats)))
        return
    from bench_filter import machine_info

    rows = []
    for num in args.landmarks:
        for batch in args.batches:
            for mode in MODES:
                cmd = [sys.executable, __file__, "--worker", str(num), str(batch), mode]
                cmd += ["--steps", str(args.steps), "--repeats", str(args.repeats)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True)
                row = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(
                    f"N={num:3d} B={batch:4d} {mode:32s} {row['seconds']:8.3f} s "
                    f"{row['steps_per_second']:9.0f} traj-steps/s "
                    f"peak RSS {row['peak_rss_mib']:6.0f} MiB"
                )
    info = machine_info()
    lines = [
        "# EKF-SLAM benchmark",
        "",
        "`python benchmarks/bench_slam.py --write` — the camera SLAM scenario",
        "(`configs/diffdrive_camera_slam.yaml`, landmarks unknown to the filter) with N",
        f"landmarks, T = {args.steps} steps, float64; best of {args.repeats} runs after a",
        "warm-up; forward+backward with a checkpointed unroll (every "
        f"{CHECKPOINT_EVERY} steps) and without one;",
        "peak RSS of the worker process (data and autograd graph included); the",
        "checkpointed rows run with `torchekf.memory.return_freed_memory()`, as training",
        "does for a checkpointed unroll (without it checkpointing saves no resident memory).",
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
        f"({info['threads']} threads), Python {info['python']}.",
        "",
        "| N | B | mode | time (s) | trajectory-steps / s | peak RSS (MiB) | active slots at T |",
        "|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['landmarks']} | {r['batch']} | {r['mode']} | {r['seconds']:.3f} | "
            f"{r['steps_per_second']:.0f} | {r['peak_rss_mib']:.0f} | {r['active_at_end']:.1f} |"
        )
    lines += [
        "",
        "Landmarks in view per step: "
        + ", ".join(
            f"N = {r['landmarks']}: {r['visible_per_step']:.2f}"
            for r in rows
            if r["batch"] == args.batches[-1] and r["mode"] == "forward"
        )
        + ".",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        (HERE / "RESULTS_slam.md").write_text(text)


if __name__ == "__main__":
    main()
