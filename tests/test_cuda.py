"""The filter on a CUDA device: the same values and gradients as on the CPU, and no host
synchronisation inside the time loop. Skipped where no CUDA device is present (the
CPU-only suite checks the same code paths: tests/test_lean_step.py)."""

import pytest
import torch
from helpers import camera_data, camera_filter, run_camera
from test_lean_step import gated_camera_filter

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def outputs_and_gradients(ekf, data) -> list[torch.Tensor]:
    ekf.zero_grad()
    res = run_camera(ekf, data)
    res.log_likelihood.sum().backward()
    values = [res.mean, res.cov, res.log_likelihood, res.innovations["camera"]]
    return [v.detach().cpu() for v in values] + [p.grad.cpu() for p in ekf.parameters()]


@pytest.mark.parametrize("variant", ["plain", "gated"])
@pytest.mark.parametrize("compiled", [False, True])
def test_cuda_equals_cpu(variant, compiled):
    ekf = camera_filter() if variant == "plain" else gated_camera_filter("reject", "predicted")
    data = camera_data(ekf, 8, 15, seed=2)
    cpu = outputs_and_gradients(ekf, data)
    ekf.to("cuda")
    ekf.compile_step = compiled
    on_gpu = {k: (v.to("cuda") if isinstance(v, torch.Tensor) else v) for k, v in data.items()}
    gpu = outputs_and_gradients(ekf, on_gpu)
    for a, b in zip(cpu, gpu):
        assert float((a - b).abs().max()) <= 1e-10 * max(1.0, float(a.abs().max()))


def test_no_synchronisation_inside_the_loop():
    """With CUDA's sync debug mode set to error, only the checks before and after the
    loop may synchronise: the run is done with the loop's steps under the mode."""
    ekf = camera_filter().to("cuda")
    data = {
        k: (v.to("cuda") if isinstance(v, torch.Tensor) else v)
        for k, v in camera_data(ekf, 4, 10).items()
    }
    step = ekf._step

    def strict_step(*args):
        torch.cuda.set_sync_debug_mode("error")
        try:
            return step(*args)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    ekf._step = strict_step
    res = run_camera(ekf, data)
    assert torch.isfinite(res.log_likelihood).all()
