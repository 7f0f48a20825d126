"""The lean step of the EKF: no host synchronisation inside the time loop, one graph for
``torch.compile``, and a compiled step whose outputs and gradients equal the eager ones."""

import logging
import warnings

import pytest
import torch
import torch._dynamo
import yaml
from helpers import CONFIG_DIR, camera_data, camera_filter, run_camera
from torch.profiler import ProfilerActivity, profile

import torchekf.filter as filter_module
from torchekf.filter import ExtendedKalmanFilter, measured_blocks, temporarily
from torchekf.fisher import nll_hessian
from torchekf.spec import build_filter

# The ops by which a tensor value reaches Python (a host synchronisation on a GPU).
HOST_READS = ("aten::_local_scalar_dense", "aten::item", "aten::is_nonzero")


def gated_camera_filter(mode: str, statistic: str) -> ExtendedKalmanFilter:
    base = camera_filter()
    return ExtendedKalmanFilter(
        base.motion,
        base.process_noise,
        dict(base.sensors),
        dict(base.measurement_noise),
        gates={"camera": 0.999},
        gate_modes={"camera": mode},
        gate_statistics={"camera": statistic},
    )


VARIANTS = {
    "plain": lambda: camera_filter(),
    "reject, leave-one-out": lambda: gated_camera_filter("reject", "leave_one_out"),
    "huber": lambda: gated_camera_filter("huber", "predicted"),
}


def host_reads(ekf: ExtendedKalmanFilter, data: dict, **options) -> int:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run_camera(ekf, data, **options)
    return sum(e.count for e in prof.key_averages() if e.key in HOST_READS)


# Every gate path in the information form; the covariance form's own operations once.
PATHS = [(v, "information") for v in VARIANTS] + [("reject, leave-one-out", "covariance")]


@pytest.mark.parametrize("variant, form", PATHS)
def test_host_reads_do_not_grow_with_the_number_of_steps(variant, form):
    """The compaction sizes, skipped updates and factorisation checks are decided once per
    run, so the count of tensor-to-Python reads is the same for 4 and for 16 steps (the
    old step read two per sensor and step, and two per Cholesky factorisation)."""
    ekf = VARIANTS[variant]()
    short, long = camera_data(ekf, 3, 4), camera_data(ekf, 3, 16)
    counts = [host_reads(ekf, d, update_form=form) for d in (short, long)]
    assert counts[0] == counts[1], counts


@pytest.mark.parametrize("variant, form", PATHS)
def test_step_is_one_graph_for_torch_compile(variant, form):
    """Dynamo traces the lean step whole: no graph break, so ``compile_step`` compiles
    every operation of a step into one graph (the information form's step packed, with
    ``compile_step``'s padding to a fixed row count; the covariance form's padded)."""
    ekf = VARIANTS[variant]()
    data = camera_data(ekf, 3, 2)
    order = ("camera",)
    with temporarily(ekf, compile_step=True):
        plan = ekf.update_schedule(
            {"camera": data["meas_camera"]}, {"camera": data["mask_camera"]}, order, form
        )["camera"]
    assert (plan.blocks[0] is None) == (form == "covariance")
    # The information form's camera returns its per-block outputs by row.
    assert (plan.triples is None) == (form == "covariance")
    chol = ekf.measurement_noise["camera"].cholesky()
    explanation = torch._dynamo.explain(ekf._step)(
        data["initial_mean"],
        data["initial_cov"],
        data["controls"][:, 0],
        (data["meas_camera"][:, 0],),
        (data["mask_camera"][:, 0],),
        ekf.process_noise.matrix(),
        (chol,),
        float(data["dt"]),
        order,
        (plan.kept[0],),
        (plan.blocks[0],),
        (plan.live[0],),
        (plan.rows[0],),
        (plan.slots[0],),
        (plan.triples is not None,),
        True,
        form,
        False,
    )
    assert explanation.graph_break_count == 0, [b.reason for b in explanation.break_reasons]
    assert explanation.graph_count == 1


@pytest.mark.parametrize(
    "mode, statistic, rows",
    [
        ("reject", "predicted", "fixed"),
        ("huber", "leave_one_out", "dynamic"),
        ("reject", "predicted", "slots"),
        ("huber", "leave_one_out", "slots"),
    ],
)
def test_compiled_step_equals_the_eager_step_in_values_and_gradients(
    mode, statistic, rows, monkeypatch, threads
):
    """``compile_step=True``: every output and the gradient of the log-likelihood with
    respect to every parameter (Q, R, intrinsics) equal the eager run's to 1e-12 of
    their scale (the compiled step writes its small-matrix algebra out, the eager one
    calls LAPACK / BLAS), and the steps' different numbers of measured blocks share one
    compiled graph: padded to one fixed N (this run's at most 32 rows per step) or, with
    FIXED_ROWS empty, with N dynamic. "slots": N dynamic on two threads, where the
    per-sample sums go by slot (BlockRows)."""
    if rows != "fixed":
        monkeypatch.setattr(filter_module, "FIXED_ROWS", ())
    ekf = gated_camera_filter(mode, statistic)
    data = camera_data(ekf, 4, 12, seed=3)
    threads(2 if rows == "slots" else 1)
    with filter_module.temporarily(ekf, compile_step=True):
        plan = ekf.update_schedule(
            {"camera": data["meas_camera"]}, {"camera": data["mask_camera"]}, ("camera",)
        )["camera"]
    assert all(s is not None for s in plan.slots) == (rows == "slots")
    per_step = measured_blocks(data["meas_camera"], data["mask_camera"]).sum((0, 2))
    assert len(set(per_step.tolist())) >= 3  # the steps' N differ
    assert rows != "fixed" or int(per_step.max()) <= filter_module.FIXED_ROWS[-1]
    outputs, grads = [], []
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    for compiled in (False, True):
        ekf.compile_step = compiled
        ekf.zero_grad()
        res = run_camera(ekf, data)
        res.log_likelihood.sum().backward()
        outputs.append(
            [res.mean, res.cov, res.log_likelihood, res.nis, res.innovations["camera"]]
            + [res.innovation_covs["camera"], res.masks["camera"], res.gated["camera"]]
        )
        grads.append([p.grad.clone() for p in ekf.parameters()])
    assert ekf._compiled is not None and not ekf._compile_failed  # it did compile
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs == 1
    for eager, compiled in zip(outputs[0] + grads[0], outputs[1] + grads[1]):
        if eager.dtype == torch.bool:
            assert torch.equal(eager, compiled)
        else:
            scale = max(1.0, float(eager.detach().abs().max()))
            assert float((eager.detach() - compiled.detach()).abs().max()) <= 1e-12 * scale
    assert any(bool(g.abs().max() > 0) for g in grads[1])


@pytest.fixture
def capture_only(monkeypatch):
    """Tests of the capture itself (graph counts, compile limits, recompilations) compile
    the step on the aot_eager backend: dynamo and AOTAutograd as with inductor, without
    its code generation (inductor's kernels' values are checked above, to 1e-12)."""
    monkeypatch.setattr(filter_module, "COMPILE_BACKEND", "aot_eager")


def test_hessian_of_a_compiled_filter_runs_it_eager():
    """The standard errors' Hessian back-propagates twice, which a compiled step cannot:
    :func:`torchekf.fisher.nll_hessian` runs such a filter eager (the same Hessian) and
    leaves ``compile_step`` on."""
    ekf = camera_filter()
    data = camera_data(ekf, 2, 6)
    eager, names = nll_hessian(ekf, data)
    ekf.compile_step = True
    again, _ = nll_hessian(ekf, data)
    assert ekf.compile_step and ekf._compiled is None
    assert torch.equal(eager, again) and len(names) == eager.shape[0]


def test_one_sequence_compiles_and_equals_the_eager_run():
    """B = 1 (one long log, ``torchekf filter``'s common case) compiles without falling
    back to eager (a packed step's rows all belong to sample 0: summed, not scattered)
    and gives the eager values to 1e-12."""
    ekf = camera_filter()
    data = {k: v[:1] if v.dim() else v for k, v in camera_data(ekf, 2, 8, seed=5).items()}
    results = []
    for compiled in (False, True):
        ekf.compile_step = compiled
        with torch.no_grad():
            results.append(run_camera(ekf, data))
    assert ekf._compiled is not None and not ekf._compile_failed
    assert results[0].masks["camera"].any() and not results[0].masks["camera"].all()
    pairs = [
        (getattr(r, name) for r in results) for name in ("mean", "cov", "log_likelihood", "nis")
    ]
    pairs += [(r.innovations["camera"] for r in results)]
    pairs += [(r.innovation_covs["camera"] for r in results)]
    for eager, compiled in pairs:
        assert float((eager - compiled).abs().max()) <= 1e-12 * max(1.0, float(eager.abs().max()))
    assert torch.equal(results[0].masks["camera"], results[1].masks["camera"])


def spy_on_eager_steps(ekf: ExtendedKalmanFilter) -> list[torch.Size]:
    """The batch shapes of the steps that ``ekf`` runs uncompiled from now on (once its
    compiled step is built: it compiles the ``_step`` that it finds)."""
    calls = []
    original = ekf._step

    def counted(*args):
        calls.append(args[0].shape)
        return original(*args)

    ekf._step = counted
    return calls


def test_without_gradients_every_step_runs_compiled_in_one_graph(capture_only):
    """Without gradients the first step runs the compiled step too (no requires-grad
    difference to split on), also from an expanded, non-contiguous initial covariance,
    in the one graph of the later steps; with gradients it runs eager (its belief needs
    none, the later ones do) and the values are the same."""
    ekf = camera_filter()
    data = camera_data(ekf, 3, 6, seed=2)
    ekf.compile_step = True
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    with torch.no_grad():
        reference = run_camera(ekf, data)
    # One graph for all steps: with duck sizing the first step's row offset (1) equalled
    # a stride, and the later steps compiled a second graph.
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs == 1
    eager_calls = spy_on_eager_steps(ekf)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    expanded = {**data, "initial_cov": data["initial_cov"][:1].expand(3, 3, 3)}
    assert not expanded["initial_cov"].is_contiguous()
    with torch.no_grad():
        again = run_camera(ekf, expanded)
    assert eager_calls == []
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
    assert torch.equal(expanded["initial_cov"], data["initial_cov"])  # the same values
    assert torch.equal(reference.mean, again.mean) and torch.equal(reference.cov, again.cov)
    recorded = run_camera(ekf, data)
    assert len(eager_calls) == 1
    for a, b in ((reference.mean, recorded.mean), (reference.cov, recorded.cov)):
        assert float((a - b.detach()).abs().max()) <= 1e-12


class RecordedLog(logging.Handler):
    """The messages that reach a logger's handlers."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def test_past_the_compile_limit_a_new_shape_warns_and_runs_uncompiled(monkeypatch, capture_only):
    """With ``COMPILE_LIMIT`` compilations of the step in the process, a run that needs
    another warns (naming the limit) and runs uncompiled with the eager values, instead
    of dynamo's silent fallback with a log line; a shape compiled before still runs
    compiled."""
    monkeypatch.setattr(filter_module, "COMPILE_LIMIT", 1)
    ekf = camera_filter()
    two, three = camera_data(ekf, 2, 6), camera_data(ekf, 3, 6)
    with torch.no_grad():
        eager = run_camera(ekf, three)
        ekf.compile_step = True
        run_camera(ekf, two)  # the one compilation
        graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        eager_calls = spy_on_eager_steps(ekf)
        dynamo_log = logging.getLogger("torch._dynamo.convert_frame")
        recorded = RecordedLog()
        dynamo_log.addHandler(recorded)
        try:
            with pytest.warns(UserWarning, match=r"compiled 1 times.*COMPILE_LIMIT"):
                over = run_camera(ekf, three)
        finally:
            dynamo_log.removeHandler(recorded)
        assert eager_calls == [torch.Size([3, 3])] * 6
        assert torch.equal(over.mean, eager.mean) and torch.equal(over.cov, eager.cov)
        assert torch.equal(over.log_likelihood, eager.log_likelihood)
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message="compile_step")
            run_camera(ekf, two)
    assert len(eager_calls) == 6  # B = 2 ran compiled again
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
    # Dynamo's own log line of the hit limit is dropped (the warning above replaces it).
    assert not [m for m in recorded.messages if "recompile_limit" in m], recorded.messages


@torch._dynamo.config.patch(recompile_limit=1)
def test_the_filter_compiles_its_step_past_dynamos_own_limit(capture_only):
    """The step's compilations are bounded by ``COMPILE_LIMIT``, not by dynamo's
    ``recompile_limit`` (8 by default; 1 here): a second batch size compiles a second
    graph, without a warning and without an uncompiled step."""
    ekf = camera_filter()
    ekf.compile_step = True
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("error", message="compile_step")
        run_camera(ekf, camera_data(ekf, 2, 4))
        eager_calls = spy_on_eager_steps(ekf)  # once the compiled step is built
        run_camera(ekf, camera_data(ekf, 3, 4))
    assert eager_calls == []
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs == 2
    assert torch._dynamo.config.recompile_limit == 1  # dynamo's own setting is left alone


def test_each_batch_size_compiles_its_own_static_step(monkeypatch, capture_only):
    """Static shapes, as ``dynamic=False`` would give, from the filter's compile settings
    (entered once per run, not patched around every call): every batch size compiles
    its own graphs. With dynamo's default the batch size would turn dynamic at its first
    change and a third size would reuse those graphs. (One sequence repeated, so that
    K' is the same at every B; N dynamic, so that only B can change the graphs.)"""
    monkeypatch.setattr(filter_module, "FIXED_ROWS", ())
    ekf = camera_filter()
    ekf.compile_step = True
    one = camera_data(ekf, 1, 4)
    added = []
    with torch.no_grad():
        for batch in (2, 3, 4):
            data = {
                k: v.repeat(batch, *[1] * (v.dim() - 1)) if torch.is_tensor(v) and v.dim() else v
                for k, v in one.items()
            }
            graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
            run_camera(ekf, data)
            added.append(torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs)
    assert added[0] > 0 and added == [added[0]] * 3, added
    assert torch._dynamo.config.automatic_dynamic_shapes  # dynamo's own setting is left alone


@torch._dynamo.config.patch(recompile_limit=1)
def test_a_checkpointed_compiled_unroll_compiles_its_recomputation_too(capture_only):
    """``checkpoint_every`` with ``compile_step``: the chunks' forward passes (without
    recording) are one graph — the first chunk's carry needs no gradient, a later
    one's is an output of the chunk before; detached they are alike — and their
    recomputation in the backward pass (recording) is the second, compiled during the
    backward pass under the filter's own compile limit too (dynamo's is 1 here). Only
    the first step runs eager, in the forward pass and in its recomputation, and the
    gradients equal the plain eager unroll's to 1e-12."""
    ekf = camera_filter()
    data = camera_data(ekf, 3, 6, seed=4)
    run_camera(ekf, data).log_likelihood.sum().backward()
    eager = [p.grad.clone() for p in ekf.parameters()]
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    with temporarily(ekf, compile_step=True, checkpoint_every=3):
        run_camera(ekf, data).log_likelihood.sum().backward()
        # Both graphs (past dynamo's limit of 1 it would run the frame uncompiled itself).
        assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs == 2
        eager_calls = spy_on_eager_steps(ekf)
        ekf.zero_grad()
        run_camera(ekf, data).log_likelihood.sum().backward()
    assert eager_calls == [torch.Size([3, 3])] * 2
    for plain, checkpointed in zip(eager, (p.grad for p in ekf.parameters())):
        scale = max(1.0, float(plain.abs().max()))
        assert float((plain - checkpointed).abs().max()) <= 1e-12 * scale


def test_an_unknown_compile_backend_is_an_error_naming_it(monkeypatch):
    monkeypatch.setattr(filter_module, "COMPILE_BACKEND", "tvm")
    ekf = camera_filter()
    ekf.compile_step = True
    with pytest.raises(ValueError, match=r"COMPILE_BACKEND must be one of .*got 'tvm'"):
        run_camera(ekf, camera_data(ekf, 2, 3))


def compiled_configs() -> list[str]:
    """The shipped configs that compile their filter's step."""
    names = []
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        spec = yaml.safe_load(path.read_text())
        model = spec.get("model", {})
        if model.get("compile_training") or model.get("filter", {}).get("compile_step"):
            names.append(path.name)
    return names


@pytest.mark.parametrize("config", compiled_configs())
def test_a_compiled_config_holds_no_zero_dim_buffer(config):
    """torch.compile restarts its analysis of a compiled step once for every 0-d float64
    plain tensor that the step reads (dynamo gives its value a symbolic float that the
    graph never uses, and the restart specialises it; an ``nn.Parameter`` is not wrapped
    so): ≈ 12 s of a cold compile of the default scenario's training step. No filter of
    a config that compiles its step holds one among its buffers (the camera's skew
    offset is a 1-vector for this)."""
    assert "diffdrive_camera.yaml" in compiled_configs()
    spec = yaml.safe_load((CONFIG_DIR / config).read_text())
    ekf = build_filter(spec["model"]["filter"], base_dir=CONFIG_DIR, dtype=torch.float64)
    buffers = list(ekf.named_buffers())
    assert any(name.endswith("skew_offset") for name, _ in buffers)
    assert [name for name, t in buffers if t.dim() == 0] == []


# Run in a fresh process: inductor keeps its SIMD answers per process. It prints what
# inductor would pick for a SIMD compilation, and whether a compiled x + δ (its kernel
# possibly loaded from the shared compile cache) equals the eager sum.
SIMD_PROBE = """
import json, sys
import torch
sys.path.insert(0, sys.argv[2])
if sys.argv[1] == "train":
    from helpers import camera_data, camera_filter, run_camera
    ekf = camera_filter()
    ekf.compile_step = True
    run_camera(ekf, camera_data(ekf, 3, 4, seed=9)).log_likelihood.sum().backward()
from torch._inductor import cpu_vec_isa
x = torch.linspace(-20.0, 20.0, 40, dtype=torch.float64).reshape(2, 5, 4)
delta = torch.linspace(0.0, 1.0, 40, dtype=torch.float64).reshape(2, 5, 4)
summed = torch.compile(torch.add, fullgraph=True, dynamic=False)(x, delta)
print(json.dumps({
    "picked": str(cpu_vec_isa.pick_vec_isa()),
    "usable": [str(isa) for isa in cpu_vec_isa.supported_vec_isa_list if isa],
    "sum_equal": torch.equal(summed, x + delta),
}))
"""


def test_a_compiled_training_step_leaves_the_users_compilations_their_simd():
    """The step compiles scalar C++ (``cpp.simdlen`` 1) without answering inductor's
    per-process SIMD probe for it: after a compiled forward and backward, inductor picks
    the same instruction set for the user's own compilations as in a process that never
    ran the filter, and a kernel that such a process compiled (shared compile cache)
    computes the right values. With the probe answered "no SIMD" (``cpp.vec_isa_ok``
    False), AVX-512 machines got AVX2 kernels, and AVX-512 kernels from the cache wrote
    part of their output."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    tests_dir = str(Path(__file__).parent)

    def probe(mode: str) -> dict:
        out = subprocess.run(
            [sys.executable, "-c", SIMD_PROBE, mode, tests_dir],
            capture_output=True,
            text=True,
            check=True,
        )
        return json.loads(out.stdout.strip().splitlines()[-1])

    untouched = probe("plain")
    trained = probe("train")
    assert trained["picked"] == untouched["picked"]
    assert trained["usable"] == untouched["usable"]
    assert untouched["sum_equal"] and trained["sum_equal"]
