"""The ``torchekf`` command line: simulate data, run batch inference, export parameters.

torchekf simulate --config configs/diffdrive_camera.yaml --output data.npz
torchekf filter --params learned_params.yaml --input data.npz --output est.npz
torchekf export --checkpoint runs/.../last.ckpt --output params.yaml
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import yaml

__all__ = ["main"]


def _simulation_section(config: dict, path: Path) -> dict:
    """The simulation spec of a training config (``data.simulation``) or a bare one."""
    if "data" in config:
        data = config["data"] or {}
        sim = data.get("simulation") if isinstance(data, dict) else None
        if sim is None and isinstance(data, dict) and "init_args" in data:
            sim = (data["init_args"] or {}).get("simulation")
        if sim is None:
            raise SystemExit(f"error: {path} has no data.simulation section to simulate from")
        return sim
    return config


def cmd_simulate(args: argparse.Namespace) -> None:
    from torchekf.io import export_params, save_data
    from torchekf.sim import simulate_from_spec

    path = Path(args.config)
    config = yaml.safe_load(path.read_text())
    sim = _simulation_section(config, path)
    torch.set_default_dtype(torch.float64)
    data, true_filter = simulate_from_spec(
        sim, seed=args.seed, num_sequences=args.num_sequences, base_dir=path.parent
    )
    save_data(args.output, data)
    shapes = ", ".join(f"{k} {tuple(v.shape)}" for k, v in data.items())
    print(f"wrote {args.output}: {shapes}")
    if args.params_output:
        paths = export_params(true_filter, args.params_output, float(data["dt"]))
        print(f"wrote the generating (true) filter to {paths[0]} and {paths[1]}")


def cmd_filter(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from torchekf.io import load_data, load_params

    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    ekf, dt = load_params(args.params, dtype=dtype)
    ekf.eval()
    data = load_data(args.input, ekf=ekf, dtype=dtype)
    data_dt = float(data["dt"])
    if abs(data_dt - dt) > 1e-12 * max(dt, 1.0):
        raise SystemExit(
            f"error: dt of {args.input} is {data_dt} s but the params were learned at dt = {dt} s"
        )
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    batch = data["controls"].shape[0]
    chunk = args.batch_size or batch
    outputs: dict[str, list[np.ndarray]] = {"mean": [], "cov": [], "log_likelihood": [], "nis": []}
    if args.threads:
        torch.set_num_threads(args.threads)
    with torch.no_grad():
        for start in tqdm(
            range(0, batch, chunk), desc="filtering", unit="chunk", disable=args.quiet
        ):
            sl = slice(start, start + chunk)
            result = ekf(
                data["controls"][sl],
                {n: data[f"meas_{n}"][sl] for n in sensors},
                data["initial_mean"][sl],
                data["initial_cov"][sl],
                dt,
                {n: data[f"mask_{n}"][sl] for n in sensors},
                return_innovations=False,
            )
            fields = ["mean", "cov", "log_likelihood", "nis"]
            if getattr(result, "landmarks", None) is not None:  # EKF-SLAM: the map too
                fields += ["landmarks", "landmark_cov", "landmark_active"]
            for field in fields:
                outputs.setdefault(field, []).append(getattr(result, field).numpy())
    arrays = {k: np.concatenate(v) for k, v in outputs.items()}
    np.savez_compressed(args.output, **arrays)
    print(
        f"wrote {args.output}: mean {arrays['mean'].shape}, cov {arrays['cov'].shape}, "
        f"log_likelihood {arrays['log_likelihood'].shape}; mean log-likelihood per step "
        f"{arrays['log_likelihood'].mean():.4f}"
    )


def cmd_export(args: argparse.Namespace) -> None:
    from torchekf.io import export_params
    from torchekf.spec import build_filter

    ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    hparams = ckpt.get("hyper_parameters") or {}
    if "filter" not in hparams:
        raise SystemExit(
            f"error: {args.checkpoint} has no 'filter' hyper-parameter "
            "(not an EKFLearner checkpoint)"
        )
    dtype = {"float64": torch.float64, "float32": torch.float32}[hparams.get("dtype", "float64")]
    ekf = build_filter(hparams["filter"], dtype=dtype)
    state = {k[len("ekf.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("ekf.")}
    ekf.load_state_dict(state)
    dt = args.dt if args.dt is not None else ckpt.get("torchekf_dt")
    if dt is None:
        raise SystemExit("error: the checkpoint does not record dt; pass --dt")
    paths = export_params(ekf, args.output, dt)
    print(f"wrote {paths[0]} and {paths[1]}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchekf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="simulate sequences from a config into an npz file")
    sim.add_argument("--config", required=True, help="training config or simulation spec (YAML)")
    sim.add_argument("--output", required=True, help="npz file to write")
    sim.add_argument("--seed", type=int, default=None, help="override the simulation seed")
    sim.add_argument("--num-sequences", type=int, default=None, help="override num_sequences")
    sim.add_argument(
        "--params-output", default=None, help="also export the true filter's params (.yaml)"
    )
    sim.set_defaults(func=cmd_simulate)

    flt = sub.add_parser("filter", help="CPU batch inference over every sequence of an npz file")
    flt.add_argument("--params", required=True, help="exported params YAML")
    flt.add_argument("--input", required=True, help="npz data file")
    flt.add_argument(
        "--output", required=True, help="npz file to write (mean, cov, log_likelihood)"
    )
    flt.add_argument("--batch-size", type=int, default=256, help="sequences per chunk (0 = all)")
    flt.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    flt.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    flt.add_argument("--quiet", action="store_true", help="no progress bar")
    flt.set_defaults(func=cmd_filter)

    exp = sub.add_parser(
        "export", help="write params YAML + safetensors from a training checkpoint"
    )
    exp.add_argument("--checkpoint", required=True, help="Lightning checkpoint (.ckpt)")
    exp.add_argument("--output", required=True, help="params path (.yaml; .safetensors beside it)")
    exp.add_argument("--dt", type=float, default=None, help="step length, if not in the checkpoint")
    exp.set_defaults(func=cmd_export)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``torchekf`` console script."""
    from torchekf.memory import return_freed_memory

    return_freed_memory()
    args = build_parser().parse_args(argv)
    if getattr(args, "batch_size", 1) is not None and getattr(args, "batch_size", 1) < 0:
        raise SystemExit("error: --batch-size must be >= 0")
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
