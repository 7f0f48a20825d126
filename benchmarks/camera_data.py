"""The benchmarks' camera scenario: ``configs/diffdrive_camera.yaml``'s simulation (its
*true* filter: differential drive + pinhole-depth camera, 60 known landmarks), float64,
and one timed run of the filter on it."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from torchekf.filter import ExtendedKalmanFilter
from torchekf.io import run_on_data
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


def torchekf_run(ekf: ExtendedKalmanFilter, data: dict[str, torch.Tensor], mode: str) -> None:
    """One run of ``mode``'s kind ("forward…" or "forward+backward…"): forward without
    gradients, or forward+backward (log-likelihood summed, ``backward``)."""
    if mode.split(",")[0] == "forward":
        with torch.no_grad():
            run_on_data(ekf, data, return_innovations=False)
    else:
        ekf.zero_grad()
        run_on_data(ekf, data, return_innovations=False).log_likelihood.sum().backward()
