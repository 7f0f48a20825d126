"""The checkpointed unroll of the EKF (``checkpoint_every``): identical values and
gradients, a smaller autograd graph, the spec key round-trips, bad values are refused;
the time loop pauses Python's cyclic collector."""

from __future__ import annotations

import gc

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, camera_data, camera_filter, run_camera

from torchekf.fisher import nll_hessian
from torchekf.spec import ConfigError, build_filter, filter_spec
from torchekf.unroll import scan


def _outputs_and_grads(ekf, data, every):
    ekf.checkpoint_every = every
    ekf.zero_grad()
    out = run_camera(ekf, data)
    out.log_likelihood.sum().backward()
    grads = {n: p.grad.clone() for n, p in ekf.named_parameters() if p.grad is not None}
    return out, grads


@pytest.mark.parametrize("every", [1, 7, 40])
def test_checkpointed_values_and_gradients_equal_the_plain_ones(every):
    """Chunks of 1 step, chunks that do not divide T = 23, and one chunk longer than T."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=23)
    plain, g_plain = _outputs_and_grads(ekf, data, None)
    chunked, g_chunked = _outputs_and_grads(ekf, data, every)
    for field in ("mean", "cov", "log_likelihood", "nis", "count"):
        torch.testing.assert_close(
            getattr(chunked, field), getattr(plain, field), rtol=0, atol=1e-12
        )
    for name in ("innovations", "innovation_covs", "masks"):
        a, b = getattr(chunked, name), getattr(plain, name)
        assert a.keys() == b.keys() == {"camera"}
        torch.testing.assert_close(a["camera"], b["camera"], rtol=0, atol=1e-12)
    assert g_plain.keys() == g_chunked.keys()
    assert {
        "process_noise.log_std",
        "measurement_noise.camera.log_std",
        "sensors.camera.intrinsics.focal_scale",
    } <= g_plain.keys()
    for name, grad in g_plain.items():
        assert grad.abs().sum() > 0
        torch.testing.assert_close(g_chunked[name], grad, rtol=1e-10, atol=1e-12)


def test_checkpointed_gradients_reach_the_inputs_and_second_derivatives_are_refused():
    """The chunks differentiate w.r.t. the run's inputs (controls, measurements, initial
    belief) as well as the models' parameters. A chunk has no double backward: asking
    for one raises, and the observed information runs the unroll plainly (the same
    Hessian)."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=9)
    names = ("controls", "meas_camera", "initial_mean", "initial_cov")
    grads = []
    for every in (None, 4):
        ekf.checkpoint_every = every
        inputs = {k: v.clone().requires_grad_(k in names) for k, v in data.items()}
        inputs["meas_camera"] = inputs["meas_camera"].nan_to_num(0.0).detach().requires_grad_()
        out = run_camera(ekf, inputs)
        loss = out.log_likelihood.sum() + out.mean.pow(2).sum()
        grads.append(torch.autograd.grad(loss, [inputs[k] for k in names]))
    for name, a, b in zip(names, *grads):
        assert a.abs().max() > 0, name
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=name)
    loss = run_camera(ekf, data).log_likelihood.sum()
    with pytest.raises(RuntimeError, match="checkpointed unroll .* has no second derivatives"):
        torch.autograd.grad(loss, ekf.process_noise.log_std, create_graph=True)
    hessians = []
    for every in (None, 4):
        ekf.checkpoint_every = every
        hessians.append(nll_hessian(ekf, data)[0])
    assert ekf.checkpoint_every == 4
    assert hessians[0].abs().max() > 0
    torch.testing.assert_close(hessians[1], hessians[0], rtol=0, atol=0)


def _saved_bytes(ekf, data) -> int:
    """Bytes that autograd keeps for the backward pass while the forward runs."""
    total = 0

    def pack(t):
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        run_camera(ekf, data, return_innovations=False).log_likelihood.sum()
    return total


def test_checkpointing_keeps_only_the_chunk_boundaries():
    """Autograd's saved tensors during the forward pass: all T steps' intermediates
    without checkpointing; with chunks of 10 over T = 100, the chunk inputs only."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=4, steps=100)
    ekf.checkpoint_every = None
    plain = _saved_bytes(ekf, data)
    ekf.checkpoint_every = 10
    chunked = _saved_bytes(ekf, data)
    assert chunked < plain / 20


def test_checkpoint_every_is_a_spec_key_that_round_trips():
    spec = yaml.safe_load((CONFIG_DIR / "diffdrive_camera.yaml").read_text())["model"]["filter"]
    spec["checkpoint_every"] = 25
    ekf = build_filter(spec, base_dir=CONFIG_DIR)
    assert ekf.checkpoint_every == 25
    assert filter_spec(ekf)["checkpoint_every"] == 25
    assert build_filter(filter_spec(ekf)).checkpoint_every == 25
    del spec["checkpoint_every"]
    plain = build_filter(spec, base_dir=CONFIG_DIR)
    assert plain.checkpoint_every is None and "checkpoint_every" not in filter_spec(plain)
    for bad in (0, -3, 2.5, True, "10"):
        spec["checkpoint_every"] = bad
        with pytest.raises(ConfigError, match="filter.checkpoint_every must be an integer >= 1"):
            build_filter(spec, base_dir=CONFIG_DIR)


def test_checkpoint_every_below_one_is_refused_by_the_filter():
    ekf = camera_filter()
    with pytest.raises(ValueError, match="checkpoint_every must be >= 1 or None, got 0"):
        type(ekf)(
            ekf.motion,
            ekf.process_noise,
            dict(ekf.sensors),
            dict(ekf.measurement_noise),
            checkpoint_every=0,
        )


def _recording_step(seen: list[tuple[bool, bool]], fail_at: int | None = None):
    """A scalar step x → 2x that records (collector on, grad recording) at every call."""

    def step(t, carry, inputs):
        if t == fail_at:
            raise RuntimeError("step failed")
        seen.append((gc.isenabled(), torch.is_grad_enabled()))
        (x,) = carry
        return (2 * x,), (x,)

    return step


@pytest.mark.parametrize("every", [None, 2])
def test_the_time_loop_pauses_the_cyclic_collector_and_restores_it(every):
    """Every step — the forward's and a checkpointed chunk's recomputation in backward —
    runs with Python's cyclic collector off; it is on again after the loop, off again if
    it was off before, and on again when a step raises."""
    seen: list[tuple[bool, bool]] = []
    x = torch.ones(1, requires_grad=True)
    assert gc.isenabled()
    (final,), (xs,) = scan(_recording_step(seen), (x,), 5, every)
    assert gc.isenabled()
    (final + xs.sum()).backward()
    assert gc.isenabled()
    torch.testing.assert_close(x.grad, torch.tensor([32.0 + 31.0]))
    recomputed = [grad for _, grad in seen if grad] if every else []
    assert len(seen) == 5 + (5 if every else 0) and len(recomputed) == (5 if every else 0)
    assert not any(on for on, _ in seen)
    gc.disable()
    try:
        scan(_recording_step(seen), (x,), 3)
        assert not gc.isenabled()
    finally:
        gc.enable()
    with pytest.raises(RuntimeError, match="step failed"):
        scan(_recording_step(seen, fail_at=2), (x,), 4)
    assert gc.isenabled()


def test_the_filter_builds_its_schedule_with_the_collector_paused(monkeypatch):
    """The schedule's per-step tensors live through the run: the filter builds it with
    the collector paused too (else they reach its oldest generation), and resumes it
    after the run."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=2, steps=5)
    seen = []
    schedule = type(ekf).update_schedule

    def recording(self, *args, **kwargs):
        seen.append(gc.isenabled())
        return schedule(self, *args, **kwargs)

    monkeypatch.setattr(type(ekf), "update_schedule", recording)
    with torch.no_grad():
        run_camera(ekf, data)
    assert seen == [False] and gc.isenabled()
