"""Slowdown of concurrent jobs with torch's default intra-op threads against one thread
each (README: "we saw 6× slowdowns" when several jobs share the cores).

Workload: a forward+backward pass of the innovation NLL of the ``diffdrive_camera`` true
filter over B × T (default 64 × 50), in a fresh process. It runs alone with torch's
default threads, then J copies at once with the default threads, then J copies at once
with one thread each (``OMP_NUM_THREADS=1``); the script prints each case's mean wall
time per job and its ratio to the job run alone.

    python scripts/thread_contention.py [--jobs J] [--batch 64] [--steps 50]

J defaults to the number of cores. The result depends on what else runs on the machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "diffdrive_camera.yaml"


def workload(batch: int, steps: int) -> float:
    """Seconds for one forward+backward pass (simulation not timed)."""
    import torch
    import yaml

    from torchekf.sim import simulate_from_spec

    torch.set_default_dtype(torch.float64)
    sim = yaml.safe_load(CONFIG.read_text())["data"]["simulation"]
    sim.update(num_sequences=batch, num_steps=steps)
    data, ekf = simulate_from_spec(sim, base_dir=CONFIG.parent)
    start = time.perf_counter()
    result = ekf(
        data["controls"],
        {"camera": data["meas_camera"]},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {"camera": data["mask_camera"]},
        return_innovations=False,
    )
    (-result.log_likelihood.mean()).backward()
    return time.perf_counter() - start


def run_jobs(count: int, one_thread: bool, batch: int, steps: int) -> float:
    """Start ``count`` workers at once; the mean of their timed seconds."""
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    if one_thread:
        env["OMP_NUM_THREADS"] = "1"
    command = [sys.executable, __file__, "--worker", "--batch", str(batch), "--steps", str(steps)]
    workers = [
        subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True) for _ in range(count)
    ]
    times = [float(w.communicate()[0]) for w in workers]
    if any(w.returncode for w in workers):
        raise SystemExit("a worker failed")
    return sum(times) / len(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=os.cpu_count(), help="J concurrent jobs")
    parser.add_argument("--batch", type=int, default=64, help="B sequences")
    parser.add_argument("--steps", type=int, default=50, help="T steps")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(workload(args.batch, args.steps))
        return
    alone = run_jobs(1, False, args.batch, args.steps)
    print(f"workload: forward+backward, {CONFIG.stem}, B = {args.batch}, T = {args.steps}")
    print("| jobs at once | threads per job | s per job | vs alone |")
    print("|---:|---|---:|---:|")
    print(f"| 1 | default | {alone:.2f} | 1.0× |")
    for one_thread in (False, True):
        seconds = run_jobs(args.jobs, one_thread, args.batch, args.steps)
        threads = "1" if one_thread else "default"
        print(f"| {args.jobs} | {threads} | {seconds:.2f} | {seconds / alone:.1f}× |")


if __name__ == "__main__":
    main()
