"""The README's scenario table: run ``python -m training fit --config configs/<name>.yaml``
for every config (or those named) and print one Markdown row per run.

    python scripts/scenario_table.py                          # every config, as configured
    python scripts/scenario_table.py linear_cv ackermann_lidar
    python scripts/scenario_table.py quadrotor_imu_gps -- --data.simulation.num_sequences 1024 \\
        --trainer.max_epochs 1                                # the README's 1,024-sequence run

Arguments after ``--`` are LightningCLI overrides given to every run. Each run is its own
process (the wall time is that of the command; set ``OMP_NUM_THREADS=1`` when other jobs
share the cores) writing into a temporary directory. Columns: the worst relative error of
the learned σ, Q and R apart (σ held ``fixed`` left out), then the worst absolute error
of the correlations, the worst relative error of the focal lengths f, the worst error of
the principal point c in px and the signed relative errors of the geometry (wheelbase L,
wheel diameter D, axle length ℓ, stereo baseline b); the held-out position RMSE of the
learned filter relative to the filter with the true parameters; the held-out NIS ratio
(Σ NIS / Σ measured scalars); the wall time.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from torchekf.io import load_params
from torchekf.report import parameter_values
from torchekf.spec import build_filter

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "configs"
GEOMETRY = {".wheelbase": "L", ".wheel_diameter": "D", ".axle_length": "ℓ", ".baseline": "b"}
HEADER = (
    "| config | worst learned error | held-out RMSE vs true params | NIS ratio | wall time |\n"
    "|---|---|---|---|---:|"
)


def fit(config: Path, overrides: list[str], workdir: Path) -> tuple[dict, dict, float]:
    """Run the training command.

    Returns:
        (learned values as :func:`~torchekf.report.parameter_values`, the exported
        ``info`` (held-out metrics), wall time in seconds).
    """
    export = workdir / "learned.yaml"
    command = [
        sys.executable,
        "-m",
        "training",
        "fit",
        "--config",
        str(config),
        "--trainer.default_root_dir",
        str(workdir),
        "--model.export_path",
        str(export),
        "--trainer.enable_progress_bar",
        "false",
        *overrides,
    ]
    start = time.perf_counter()
    subprocess.run(command, check=True, cwd=REPO)
    seconds = time.perf_counter() - start
    learned = parameter_values(load_params(export)[0])
    return learned, yaml.safe_load(export.read_text())["info"], seconds


def worst_errors(learned: dict[str, float], true: dict[str, float]) -> str:
    """The 'worst learned error' cell (see the module docstring)."""

    common = [k for k in learned if k in true and not k.endswith("(fixed)")]
    sigma = []
    for group in ("Q", "R"):
        stds = [k for k in common if k.startswith(f"{group}.") and ".std[" in k]
        errors = [abs(learned[k] / true[k] - 1) for k in stds]
        if errors:
            sigma.append(f"{100 * max(errors):.2f} % ({group})")
    parts = ["σ " + ", ".join(sigma)]
    corr = [abs(learned[k] - true[k]) for k in common if ".corr[" in k]
    if corr:
        parts.append(f"correlations {max(corr):.3f}")
    focal = [abs(learned[k] / true[k] - 1) for k in common if k.endswith((".fx", ".fy"))]
    if focal:
        parts.append(f"f {100 * max(focal):.2f} %")
    center = [abs(learned[k] - true[k]) for k in common if k.endswith((".cx", ".cy"))]
    if center:
        parts.append(f"c {max(center):.3f} px")
    for suffix, symbol in GEOMETRY.items():
        for key in [k for k in common if k.endswith(suffix)]:
            parts.append(f"{symbol} {100 * (learned[key] / true[key] - 1):+.2g} %")
    return ", ".join(parts)


def row(name: str, learned: dict[str, float], info: dict, seconds: float) -> str:
    """One Markdown row for a run of ``configs/<name>.yaml`` (values as :func:`fit`'s)."""
    config = CONFIG_DIR / f"{name}.yaml"
    truth = yaml.safe_load(config.read_text())["data"]["simulation"]["filter"]
    true = parameter_values(build_filter(truth, base_dir=CONFIG_DIR))
    held_out, reference = info["held_out"], info["held_out_true_params"]
    rmse = 100 * (held_out["position_rmse"] / reference["position_rmse"] - 1)
    minutes, secs = divmod(round(seconds), 60)
    wall = f"{minutes} min {secs} s" if minutes else f"{secs} s"
    return (
        f"| `{name}.yaml` | {worst_errors(learned, true)} | {rmse:+.2f} % "
        f"| {held_out['nis_ratio']:.3f} | {wall} |"
    )


def main() -> None:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    names, overrides = argv[:split], argv[split + 1 :]
    if any(n.startswith("-") for n in names):
        raise SystemExit(__doc__)
    names = names or [p.stem for p in sorted(CONFIG_DIR.glob("*.yaml"))]
    rows = []
    for name in names:
        with tempfile.TemporaryDirectory() as workdir:
            learned, info, seconds = fit(CONFIG_DIR / f"{name}.yaml", overrides, Path(workdir))
        rows.append(row(name, learned, info, seconds))
        print(rows[-1], flush=True)
    print("\n" + HEADER + "\n" + "\n".join(rows))


if __name__ == "__main__":
    main()
