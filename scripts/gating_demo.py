"""Learning with outliers: a config's scenario with a fraction of the measured blocks
replaced by s-σ outliers, learned from its wrong initial values without a gate, with the
χ² gate rejecting outliers, and with its robust alternative, Huber down-weighting
(README, "Outlier gating").

Each run is ``python -m training fit --config <config>`` with the simulation's
``outliers: {<sensor>: {fraction, scale}}`` set and, for the gated runs, the sensor's
``gate`` (and ``gate_mode: huber``) and ``model.gate_from_epoch: converged``
(``trainer.max_epochs`` raised to 20 for the two stages). Prints, per run, every learned
σ's error against the truth, and for the gated runs how many of the held-out outliers
the learned filter's gate acts on (rejects or down-weights) and how many clean blocks.

    python scripts/gating_demo.py [--config configs/diffdrive_camera.yaml] [--sensor camera]
        [--fraction 0.01] [--scale 10] [--gate 0.999] [--num-sequences 256] [--num-steps 200]
        [--runs none,reject,huber] [--statistic predicted|leave_one_out]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
import yaml

from torchekf.io import run_on_data
from training.cli import cli_main

ROOT = Path(__file__).resolve().parents[1]


def fit(config: dict, workdir: Path, threads: int | None) -> object:
    path = workdir / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    args = ["fit", "--config", str(path), "--trainer.default_root_dir", str(workdir)]
    args += ["--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]
    args += ["--model.export_path", str(workdir / "learned.yaml"), "--model.plots", "false"]
    args += ["--model.standard_errors", "false"]
    if threads:
        args += ["--model.num_threads", str(threads)]
    return cli_main(args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "diffdrive_camera.yaml"))
    parser.add_argument("--sensor", default="camera")
    parser.add_argument("--fraction", type=float, default=0.01)
    parser.add_argument("--scale", type=float, default=10.0)
    parser.add_argument("--gate", type=float, default=0.999)
    parser.add_argument("--num-sequences", type=int, default=None)
    parser.add_argument("--num-steps", type=int, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--runs", default="none,reject,huber", help="comma-separated: none, reject, huber"
    )
    parser.add_argument(
        "--statistic",
        default="predicted",
        choices=["predicted", "leave_one_out"],
        help="the gate's d²: against the block's own S, or against the step's other blocks",
    )
    args = parser.parse_args()
    runs = args.runs.split(",")
    if not runs or set(runs) - {"none", "reject", "huber"}:
        parser.error(f"--runs must list none, reject and/or huber, got {args.runs!r}")
    base = yaml.safe_load(Path(args.config).read_text())
    sim = base["data"]["simulation"]
    if args.num_sequences:
        sim["num_sequences"] = args.num_sequences
    if args.num_steps:
        sim["num_steps"] = args.num_steps
    sim["outliers"] = {args.sensor: {"fraction": args.fraction, "scale": args.scale}}
    urdf = ROOT / "configs"
    for spec in (base["model"]["filter"], sim["filter"]):
        for sensor in spec["sensors"].values():
            extrinsic = sensor["model"].get("extrinsic")
            if isinstance(extrinsic, dict) and "urdf" in extrinsic:
                extrinsic["urdf"] = str(urdf / extrinsic["urdf"])
    print(
        f"{Path(args.config).name}: {sim['num_sequences']} × {sim['num_steps']} sequences, "
        f"{100 * args.fraction:g} % of the {args.sensor} blocks replaced by {args.scale:g}σ "
        f"outliers; gate p = {args.gate}, statistic {args.statistic}"
    )
    for mode in runs:
        gated = mode != "none"
        config = yaml.safe_load(yaml.safe_dump(base))
        if gated:
            config["model"]["filter"]["sensors"][args.sensor]["gate"] = args.gate
            config["model"]["filter"]["sensors"][args.sensor]["gate_mode"] = mode
            config["model"]["filter"]["sensors"][args.sensor]["gate_statistic"] = args.statistic
            config["model"]["gate_from_epoch"] = "converged"
            config["trainer"]["max_epochs"] = 20
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            cli = fit(config, Path(tmp), args.threads)
            wall = time.perf_counter() - start
        learned, true = cli.model.summary["learned"], cli.model.summary["true"]
        label = {"none": "without a gate", "reject": "rejecting", "huber": "Huber"}[mode]
        rows = [
            f"{k} {100 * (v / true[k] - 1):+.2f} %"
            for k, v in learned.items()
            if ".std[" in k and k in true
        ]
        print(f"{label} ({wall:.0f} s): " + ", ".join(rows))
        if gated:
            dm = cli.datamodule
            val = dm.val_data
            ekf = cli.model.ekf
            with torch.no_grad():
                result = run_on_data(ekf, val, return_innovations=False)
            hit = val[f"outlier_{args.sensor}"]
            gate = result.gated[args.sensor]
            clean = val[f"mask_{args.sensor}"] & ~hit
            print(
                f"held-out: {int((gate & hit).sum())} of {int(hit.sum())} outliers beyond the gate "
                f"({100 * (gate & hit).sum() / hit.sum():.1f} %), "
                f"{int((gate & clean).sum())} of {int(clean.sum())} clean blocks "
                f"({100 * (gate & clean).sum() / clean.sum():.2f} %)"
            )


if __name__ == "__main__":
    main()
