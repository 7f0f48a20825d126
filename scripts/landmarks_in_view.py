"""Landmarks in view per step in the simulated training data of the configs.

Backs the README's "≈ 2.7 in view per step" (``diffdrive_camera``). For every sensor
with more than one landmark block, the number of measured landmarks per (sequence, step)
(``mask_<name>`` summed over the landmarks) of the config's own training data set
(``data.simulation``: its sequences, steps and seed): mean, and 5 / 95 % quantiles.

    python scripts/landmarks_in_view.py [CONFIG ...] [--num-sequences N]

CONFIG is a file name stem in ``configs/`` (default: every config).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import yaml

from torchekf.sim import simulate_from_spec

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def in_view(config: Path, num_sequences: int | None) -> dict[str, tuple[int, torch.Tensor]]:
    """Measured landmarks per (sequence, step) of every multi-landmark sensor.

    Returns:
        sensor name → (K landmarks, ``(B, T)`` counts).
    """
    sim = yaml.safe_load(config.read_text())["data"]["simulation"]
    data, ekf = simulate_from_spec(sim, num_sequences=num_sequences, base_dir=config.parent)
    return {
        name: (model.num_landmarks, data[f"mask_{name}"].sum(-1).to(torch.float64))
        for name, model in ekf.sensors.items()
        if model.num_landmarks > 1
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("configs", nargs="*", help="config stems (default: all)")
    parser.add_argument("--num-sequences", type=int, default=None, help="override B")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    names = args.configs or [p.stem for p in sorted(CONFIG_DIR.glob("*.yaml"))]
    print("| config (B × T) | sensor | K | in view per step: mean | 5 % | 95 % | max |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name in names:
        for sensor, (k, counts) in in_view(CONFIG_DIR / f"{name}.yaml", args.num_sequences).items():
            lo, hi = torch.quantile(counts.flatten(), torch.tensor([0.05, 0.95])).tolist()
            batch, steps = counts.shape
            print(
                f"| `{name}` ({batch} × {steps}) | {sensor} | {k} | {counts.mean():.2f} "
                f"| {lo:.0f} | {hi:.0f} | {counts.max():.0f} |"
            )


if __name__ == "__main__":
    main()
