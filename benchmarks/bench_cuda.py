"""Benchmark: the filter on a CUDA device, batch sizes up to 65 536, and its agreement
with the CPU.

Scenario: ``configs/diffdrive_camera.yaml`` with its *true* (simulation) filter, float64,
T = 100 (the scenario of ``bench_filterpy.py``), simulated on the CPU and moved to the
device. First the agreement: B = 64 sequences, forward and backward (log-likelihood
summed) on the CPU (eager) and on the device, eager and with the filter's
``compile_step``; the largest differences of the filtered means, covariances,
log-likelihoods and parameter gradients, divided by max(1, the quantity's largest
magnitude), must be ≤ 1e-10 or the script stops. Then one row per (mode, B): forward (no gradients)
or forward+backward, eager or compiled; after a warm-up run (which compiles, and whose
time is reported), rounds of one run each (at least 3, more while they have taken less
than 2 s, at most 10), each run between two device synchronisations; the row's time is
the best round's, its rate trajectory-steps/s = B·T / time, its peak the device memory
allocated at most during the warm-up and the rounds (``torch.cuda.max_memory_allocated``,
data included). Each compiled B is a new compilation (static shapes), so the compiled rows
are fewer. Rows run largest-last; once ``--budget`` seconds have passed, the remaining
rows are skipped and listed as such, so that a run fits a lent machine's time.

    python benchmarks/bench_cuda.py [--write] [--budget 420] [--quick] [--device cuda]

``--device cpu`` runs the same harness on the CPU (with ``--quick``: a check that the
script works, in the test suite); the figures that count are a CUDA device's, written
with ``--write`` to ``benchmarks/RESULTS_cuda.md`` with the card named.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from bench_filter import machine_info
from camera_data import scenario_data, torchekf_run

from torchekf.filter import ExtendedKalmanFilter
from torchekf.io import run_on_data

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "RESULTS_cuda.md"
STEPS = 100
AGREEMENT_BATCH = 64
TOLERANCE = 1e-10
COMPILED = ", compiled"
FORWARD_BATCHES = (1, 64, 1024, 4096, 16384, 65536)
BACKWARD_BATCHES = (64, 1024, 4096, 16384)
COMPILED_FORWARD_BATCHES = (1, 4096, 65536)
COMPILED_BACKWARD_BATCHES = (4096,)
QUICK_BATCHES = (8,)
QUICK_AGREEMENT_BATCH = 4
QUICK_STEPS = 10


def plan(quick: bool) -> list[tuple[str, int]]:
    """The rows (mode, B) in the order they run: eager, then compiled, each by B."""
    if quick:
        # Eager rows only: the agreement has compiled the step already (at another B).
        return [(m, b) for m in ("forward", "forward+backward") for b in QUICK_BATCHES]
    rows = [("forward", b) for b in FORWARD_BATCHES]
    rows += [("forward+backward", b) for b in BACKWARD_BATCHES]
    rows += [("forward" + COMPILED, b) for b in COMPILED_FORWARD_BATCHES]
    rows += [("forward+backward" + COMPILED, b) for b in COMPILED_BACKWARD_BATCHES]
    return rows


def on(data: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in data.items()}


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def outputs_and_gradients(ekf: ExtendedKalmanFilter, data: dict) -> list[torch.Tensor]:
    """Filtered means, covariances and log-likelihoods, and the gradients of their sum
    with respect to every parameter, on the CPU."""
    ekf.zero_grad()
    result = run_on_data(ekf, data, return_innovations=False)
    result.log_likelihood.sum().backward()
    values = [result.mean, result.cov, result.log_likelihood]
    grads = [p.grad for p in ekf.parameters() if p.grad is not None]
    return [v.detach().cpu() for v in values] + [g.cpu() for g in grads]


def agreement(device: torch.device, batch: int, steps: int) -> dict[str, float]:
    """The largest relative differences between the CPU's eager run and the device's
    eager and compiled runs (means, covariances, log-likelihoods, gradients) on ``batch``
    sequences of ``steps`` steps."""
    data, ekf = scenario_data(batch, steps)
    cpu = outputs_and_gradients(ekf, data)
    ekf.to(device)
    on_device = on(data, device)
    out = {}
    for label, compiled in (("eager", False), ("compiled", True)):
        ekf.compile_step = compiled
        values = outputs_and_gradients(ekf, on_device)
        diffs = [
            float((a - b).abs().max()) / max(1.0, float(a.abs().max())) for a, b in zip(cpu, values)
        ]
        for name, diff in zip(("mean", "cov", "log_likelihood"), diffs):
            out[f"{label} {name}"] = diff
        out[f"{label} gradient"] = max(diffs[3:], default=0.0)
    return out


def best_time(run: Callable[[], None], device: torch.device) -> tuple[float, float, int]:
    """``(best seconds, warm-up seconds, rounds)`` of ``run`` between synchronisations."""
    synchronize(device)
    start = time.perf_counter()
    run()
    synchronize(device)
    warm_up = time.perf_counter() - start
    times: list[float] = []
    while len(times) < 3 or (sum(times) < 2.0 and len(times) < 10):
        start = time.perf_counter()
        run()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return min(times), warm_up, len(times)


def measure(mode: str, batch: int, steps: int, device: torch.device) -> dict:
    """One row: ``mode`` on ``batch`` sequences of ``steps`` steps on ``device``."""
    data, ekf = scenario_data(batch, steps)
    ekf.to(device)
    ekf.compile_step = mode.endswith(COMPILED)
    data = on(data, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    seconds, warm_up, rounds = best_time(lambda: torchekf_run(ekf, data, mode), device)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return {
        "mode": mode,
        "batch": batch,
        "steps": steps,
        "seconds": seconds,
        "warm_up_seconds": warm_up,
        "rounds": rounds,
        "rate": batch * steps / seconds,
        "peak_mib": peak,
    }


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        return f"{props.name}, {props.total_memory / 2**30:.0f} GiB, CUDA {torch.version.cuda}"
    return f"CPU ({machine_info()['cpu']}, {torch.get_num_threads()} threads)"


def report(
    rows: list[dict], check: dict[str, float], check_batch: int, device: torch.device, command: str
) -> str:
    info = machine_info()
    title = "torchekf on a CUDA device" if device.type == "cuda" else "bench_cuda.py, dry run"
    lines = [
        f"# {title}",
        "",
        f"`{command}` — `configs/diffdrive_camera.yaml` with its true (simulation) filter, "
        f"float64, T = {rows[0]['steps'] if rows else STEPS}; see the script's docstring "
        "for the method.",
        "",
        f"Device: {device_name(device)}. Host: {info['cpu']}, {info['cores']} cores, "
        f"torch {info['torch']}, Python {info['python']}.",
        "",
        f"Agreement with the CPU (B = {check_batch}, forward and backward; max |Δ| "
        "divided by max(1, the largest magnitude)): "
        + ", ".join(f"{name} {value:.1e}" for name, value in check.items())
        + f" (tolerance {TOLERANCE:.0e}).",
        "",
        "| mode | B | rounds | time (s) | warm-up (s) | traj-steps/s | peak memory (MiB) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        if "skipped" in row:
            lines.append(f"| {row['mode']} | {row['batch']} | skipped: {row['skipped']} |||||")
            continue
        peak = "—" if row["peak_mib"] is None else f"{row['peak_mib']:.0f}"
        lines.append(
            f"| {row['mode']} | {row['batch']} | {row['rounds']} | {row['seconds']:.4f} | "
            f"{row['warm_up_seconds']:.1f} | {row['rate']:.0f} | {peak} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="the device (default cuda)")
    parser.add_argument(
        "--budget",
        type=float,
        default=420.0,
        help="seconds after which the remaining rows are skipped (default 420)",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"B = {QUICK_BATCHES}, T = {QUICK_STEPS} only"
    )
    parser.add_argument("--write", action="store_true", help=f"write {RESULTS.name}")
    parser.add_argument("--output", type=Path, help="write the table here too")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("bench_cuda: no CUDA device here (torch.cuda.is_available() is False)")
    start = time.perf_counter()
    steps = QUICK_STEPS if args.quick else STEPS
    check_batch = QUICK_AGREEMENT_BATCH if args.quick else AGREEMENT_BATCH
    check = agreement(device, check_batch, steps)
    print(
        "agreement with the CPU: " + ", ".join(f"{k} {v:.1e}" for k, v in check.items()),
        flush=True,
    )
    if not max(check.values()) <= TOLERANCE:
        sys.exit(f"the device and the CPU disagree by {max(check.values()):.1e}: aborting")
    rows: list[dict] = []
    for mode, batch in plan(args.quick):
        if time.perf_counter() - start > args.budget:
            rows.append({"mode": mode, "batch": batch, "skipped": f"past {args.budget:.0f} s"})
            print(f"{mode:26s} B={batch:6d}  skipped (budget)", flush=True)
            continue
        row = measure(mode, batch, steps, device)
        rows.append(row)
        peak = "" if row["peak_mib"] is None else f", peak {row['peak_mib']:.0f} MiB"
        print(
            f"{mode:26s} B={batch:6d}  {row['seconds']:.4f} s, {row['rate']:.0f} traj-steps/s"
            f" (warm-up {row['warm_up_seconds']:.1f} s){peak}",
            flush=True,
        )
    command = " ".join(["python benchmarks/bench_cuda.py", *sys.argv[1:]])
    text = report(rows, check, check_batch, device, command)
    print()
    print(text)
    if args.write:
        RESULTS.write_text(text)
    if args.output:
        args.output.write_text(text)


if __name__ == "__main__":
    main()
