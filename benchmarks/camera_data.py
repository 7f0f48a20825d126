"""The benchmarks' camera scenario: ``configs/diffdrive_camera.yaml``'s simulation (its
*true* filter: differential drive + pinhole-depth camera, 60 known landmarks), float64."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from torchekf.filter import ExtendedKalmanFilter
from torchekf.sim import simulate_from_spec

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "diffdrive_camera.yaml"


def scenario_data(batch: int, steps: int) -> tuple[dict[str, torch.Tensor], ExtendedKalmanFilter]:
    """Simulate ``batch`` sequences of ``steps`` steps from the config's simulation spec
    (float64, on the CPU); returns ``(data, true filter)``."""
    torch.set_default_dtype(torch.float64)
    sim = yaml.safe_load(CONFIG.read_text())["data"]["simulation"]
    return simulate_from_spec(
        {**sim, "num_steps": steps}, num_sequences=batch, base_dir=CONFIG.parent
    )
