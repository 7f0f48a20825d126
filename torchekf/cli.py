"""The ``torchekf`` command line: simulate, filter, export, check consistency, plot.

torchekf simulate --config configs/diffdrive_camera.yaml --output data.npz
torchekf filter --params learned_params.yaml --input data.npz --output est.npz
torchekf export --checkpoint runs/.../last.ckpt --output params.yaml
torchekf export --params learned_params.yaml --format camera_info opencv --output-dir out/
torchekf check --params learned_params.yaml --input data.npz
torchekf plot --params learned_params.yaml --input data.npz --output-dir plots/

Every input is validated before any work; a bad one ends in ``error: …`` naming it
(exit status 2). Outputs are written through temporary files renamed on success, so a
failure leaves no partial file. ``check`` exits 0 when every test passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from torchekf.checks import staged_outputs

__all__ = ["main", "CommandError"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}


class CommandError(SystemExit):
    """A bad input: the message is printed as ``error: …`` and the exit status is 2."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _simulation_section(config: dict, path: Path) -> dict:
    """The simulation spec of a training config (``data.simulation``) or a bare one."""
    if "data" in config:
        data = config["data"] or {}
        sim = data.get("simulation") if isinstance(data, dict) else None
        if sim is None and isinstance(data, dict) and "init_args" in data:
            sim = (data["init_args"] or {}).get("simulation")
        if sim is None:
            raise ValueError(f"{path} has no data.simulation section to simulate from")
        return sim
    return config


def cmd_simulate(args: argparse.Namespace) -> None:
    from torchekf.checks import read_yaml
    from torchekf.exports import export_params_staged
    from torchekf.io import save_data
    from torchekf.sim import simulate_from_spec

    path = Path(args.config)
    config = read_yaml(path, "config")
    sim = _simulation_section(config, path)
    torch.set_default_dtype(torch.float64)
    data, true_filter = simulate_from_spec(
        sim, seed=args.seed, num_sequences=args.num_sequences, base_dir=path.parent
    )
    output = _npz_path(args.output)
    with staged_outputs([output]) as (tmp,):
        save_data(tmp, data)
    shapes = ", ".join(f"{k} {tuple(v.shape)}" for k, v in data.items())
    print(f"wrote {output}: {shapes}")
    if args.params_output:
        paths = export_params_staged(true_filter, args.params_output, float(data["dt"]))
        print(f"wrote the generating (true) filter to {paths[0]} and {paths[1]}")


def _npz_path(path: str) -> Path:
    """numpy appends ``.npz`` to a name without it; say so up front."""
    out = Path(path)
    return out if out.suffix == ".npz" else out.with_name(out.name + ".npz")


def _load_checked(args: argparse.Namespace):
    """The filter of ``--params`` and the data of ``--input``, validated against each
    other (shapes, dtype, dt) before any work."""
    from torchekf.io import load_data, load_params

    dtype = DTYPES[args.dtype]
    ekf, dt = load_params(args.params, dtype=dtype)
    ekf.eval()
    data = load_data(args.input, ekf=ekf, dtype=dtype)
    data_dt = float(data["dt"])
    if abs(data_dt - dt) > 1e-12 * max(dt, 1.0):
        raise ValueError(
            f"dt of {args.input} is {data_dt} s but the params were learned at dt = {dt} s"
        )
    return ekf, dt, data


def cmd_filter(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    ekf, dt, data = _load_checked(args)
    output = _npz_path(args.output)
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
    with staged_outputs([output]) as (tmp,):
        np.savez_compressed(tmp, **arrays)
    print(
        f"wrote {output}: mean {arrays['mean'].shape}, cov {arrays['cov'].shape}, "
        f"log_likelihood {arrays['log_likelihood'].shape}; mean log-likelihood per step "
        f"{arrays['log_likelihood'].mean():.4f}"
    )


def _filter_from_checkpoint(path: Path):
    from torchekf.checks import CheckpointError, read_checkpoint
    from torchekf.spec import build_filter

    ckpt = read_checkpoint(path)
    hparams = ckpt["hyper_parameters"]
    dtype = DTYPES.get(hparams.get("dtype", "float64"))
    if dtype is None:
        raise CheckpointError(f"{path}: hyper-parameter dtype {hparams['dtype']!r} is unknown")
    ekf = build_filter(hparams["filter"], dtype=dtype)
    state = {k[len("ekf.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("ekf.")}
    try:
        ekf.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(
            f"{path}: its state_dict does not fit its filter hyper-parameter: {err}"
        ) from err
    return ekf, ckpt.get("torchekf_dt")


def cmd_export(args: argparse.Namespace) -> None:
    from torchekf.exports import FORMATS, export_files, export_params_staged
    from torchekf.io import load_data, load_params

    formats = list(dict.fromkeys(args.format))
    unknown = [f for f in formats if f != "params" and f not in FORMATS]
    if unknown:
        raise ValueError(f"--format {unknown}: the formats are {['params', *FORMATS]}")
    others = [f for f in formats if f != "params"]
    if "params" in formats and not args.output:
        raise ValueError("--format params needs --output (the params .yaml path)")
    if others and not args.output_dir:
        raise ValueError(f"--format {' '.join(others)} needs --output-dir")
    if "tum" in others and not args.input:
        raise ValueError("--format tum needs --input (the npz data to filter)")
    if (args.checkpoint is None) == (args.params is None):
        raise ValueError("export needs exactly one of --checkpoint and --params")
    if args.checkpoint is not None:
        ekf, dt = _filter_from_checkpoint(Path(args.checkpoint))
    else:
        ekf, dt = load_params(args.params)
    dt = args.dt if args.dt is not None else dt
    if dt is None:
        raise ValueError(f"{args.checkpoint} does not record dt; pass --dt")
    data = None
    if "tum" in others:
        dtype = next(
            (t.dtype for t in ekf.state_dict().values() if t.is_floating_point()), torch.float64
        )
        data = load_data(args.input, ekf=ekf, dtype=dtype)
    written: list[Path] = []
    if others:
        written += export_files(ekf, others, args.output_dir, dt, data, args.sequence)
    if "params" in formats:
        written += list(export_params_staged(ekf, args.output, dt))
    print("wrote " + ", ".join(str(p) for p in written))


def cmd_check(args: argparse.Namespace) -> None:
    from torchekf.consistency import check_consistency, format_consistency

    ekf, _, data = _load_checked(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    report = check_consistency(ekf, data, level=args.level)
    print(format_consistency(report, title=f"{args.params} on {args.input}"))
    if not report.passed:
        raise SystemExit(1)


def cmd_plot(args: argparse.Namespace) -> None:
    from torchekf.plots import plot_filter_run

    ekf, _, data = _load_checked(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    paths = plot_filter_run(ekf, data, args.output_dir, args.sequence, args.level)
    print("wrote " + ", ".join(str(p) for p in paths))


def _level(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value}")
    return value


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
        "export",
        help="params YAML + safetensors from a checkpoint, or deployed formats "
        "(camera_info, opencv, robot_localization, tum)",
    )
    exp.add_argument("--checkpoint", default=None, help="Lightning checkpoint (.ckpt)")
    exp.add_argument("--params", default=None, help="or an exported params YAML")
    exp.add_argument(
        "--format",
        nargs="+",
        default=["params"],
        metavar="FORMAT",
        help="params (default), camera_info, opencv, robot_localization, tum",
    )
    exp.add_argument("--output", default=None, help="params path (.yaml; .safetensors beside it)")
    exp.add_argument("--output-dir", default=None, help="directory of the other formats' files")
    exp.add_argument("--input", default=None, help="npz data to filter (format tum)")
    exp.add_argument(
        "--sequence", type=int, nargs="+", default=None, help="tum: sequences (default all)"
    )
    exp.add_argument("--dt", type=float, default=None, help="step length, if not in the checkpoint")
    exp.set_defaults(func=cmd_export)

    for name, func, what in (
        ("check", cmd_check, "NIS per sensor (and NEES) against χ² intervals; exit 1 on fail"),
        ("plot", cmd_plot, "trajectory, NIS and innovation PNGs of a filter on a data file"),
    ):
        cmd = sub.add_parser(name, help=what)
        cmd.add_argument("--params", required=True, help="exported params YAML")
        cmd.add_argument("--input", required=True, help="npz data file")
        cmd.add_argument("--level", type=_level, default=0.95, help="χ² interval level")
        cmd.add_argument("--dtype", choices=("float64", "float32"), default="float64")
        cmd.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
        if name == "plot":
            cmd.add_argument("--output-dir", required=True, help="directory of the PNGs")
            cmd.add_argument("--sequence", type=int, default=0, help="sequence to draw")
        cmd.set_defaults(func=func)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``torchekf`` console script."""
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "batch_size", 1) is not None and getattr(args, "batch_size", 1) < 0:
            raise ValueError("--batch-size must be >= 0")
        if getattr(args, "threads", 0) < 0:
            raise ValueError("--threads must be >= 0")
        args.func(args)
    except (ValueError, FileNotFoundError, torch.linalg.LinAlgError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise CommandError(str(err)) from err


if __name__ == "__main__":
    main(sys.argv[1:])
