"""The packed update: one row per measured (sample, block) pair instead of B rows of the
K' most blocks any sample measures. It must be the padded update exactly (values,
outputs scattered back to every block, gradients), with every gate, with padding rows,
and the filter must take it where the information form runs on a many-block sensor."""

import pytest
import torch
from helpers import camera_data, camera_filter, run_camera

import torchekf.filter as core
from torchekf.filter import measured_blocks, packed_blocks, update

GATES = {
    "no gate": {},
    "reject, predicted": {"gate_threshold": 4.0},
    "reject, leave-one-out": {"gate_threshold": 4.0, "gate_statistic": "leave_one_out"},
    "huber": {"gate_threshold": 2.0, "gate_mode": "huber"},
}
FIELDS = ("mean", "cov", "log_likelihood", "nis", "count", "innovation", "innovation_cov")


def one_step(seed: int = 0):
    """A camera filter and one predicted step of 5 samples with a ragged mask (5, 6, 1,
    0 and 6 blocks measured) and outliers in samples 1 and 4."""
    ekf = camera_filter(num_landmarks=36, full_r=True)
    data = camera_data(ekf, batch=5, steps=3, seed=seed)
    mean, cov = core.predict(
        data["initial_mean"],
        data["initial_cov"],
        ekf.motion,
        ekf.process_noise.matrix(),
        data["controls"][:, 0],
        float(data["dt"]),
    )
    z, mask = data["meas_camera"][:, 0].clone(), data["mask_camera"][:, 0].clone()
    seen = [torch.nonzero(measured_blocks(z, mask)[b])[:, 0] for b in range(5)]
    assert [len(k) for k in seen] == [6] * 5
    mask[0, seen[0][0]] = False
    mask[2, seen[2][1:]] = False
    mask[3] = False  # a sample that measures nothing
    z[1, seen[1][0], 0] += 40.0
    z[4, seen[4][2], 1] -= 15.0
    return ekf, mean, cov, z, mask


def run(ekf, mean, cov, z, mask, gate, blocks=None, live=None, **packed):
    """The update's outputs and the gradients of its log-likelihood (with a weighted
    innovation term, so that innovations and S reach the gradient too)."""
    modules = (ekf.sensors["camera"], ekf.measurement_noise["camera"])
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    assert params
    mean = mean.detach().requires_grad_()
    cov = cov.detach().requires_grad_()
    res = update(
        mean,
        cov,
        ekf.sensors["camera"],
        ekf.measurement_noise["camera"].cholesky(),
        z,
        None if blocks is not None else mask,
        blocks=blocks,
        live=live,
        **packed,
        **gate,
    )
    loss = res.log_likelihood.sum() + res.innovation.pow(2).sum() + res.innovation_cov.sum()
    loss = loss + res.mean.pow(2).sum() + res.cov.sum()
    grads = torch.autograd.grad(loss, [mean, cov, *params])
    return res, grads


@pytest.mark.parametrize("gate", GATES)
@pytest.mark.parametrize("padding", [False, True])
@pytest.mark.parametrize("samples", ["five", "one"])
def test_packed_update_is_the_padded_update(gate, padding, samples):
    # "one": sample 4 alone, where the packed rows go back to their blocks by a masked
    # sum instead of an index_put.
    ekf, mean, cov, z, mask = one_step()
    if samples == "one":
        mean, cov, z, mask = mean[4:5], cov[4:5], z[4:5], mask[4:5]
    present = measured_blocks(z, mask)
    blocks = torch.nonzero(present)
    live = None
    if padding:
        # Rows that point at real blocks (one of them measured) but are not live.
        extra = torch.tensor([[0, 0], [2, 5], [0, 0]] if samples == "five" else [[0, 0], [0, 5]])
        blocks = torch.cat((blocks, extra))
        live = torch.cat(
            (
                torch.ones(len(blocks) - len(extra), dtype=torch.bool),
                torch.zeros(len(extra), dtype=torch.bool),
            )
        )
    padded, padded_grads = run(ekf, mean, cov, z, mask, GATES[gate])
    packed, packed_grads = run(ekf, mean, cov, z, mask, GATES[gate], blocks, live)
    for name in FIELDS:
        a, b = getattr(padded, name), getattr(packed, name)
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12, msg=name)
    assert torch.equal(packed.used, padded.used) and torch.equal(packed.gated, padded.gated)
    if gate != "no gate":
        assert padded.gated.any()  # the gate acted
    counts = [5, 6, 1, 0, 6] if samples == "five" else [6]
    assert measured_blocks(z, mask).sum(-1).tolist() == counts
    for a, b in zip(padded_grads, packed_grads):
        assert a.abs().max() > 0
        torch.testing.assert_close(b, a, rtol=1e-11, atol=1e-11)


def padded_rows(z, mask):
    """The measured (sample, block) pairs of one step with two padding rows after them,
    one of which points at the measured block (0, k) and must not overwrite it."""
    blocks = torch.nonzero(measured_blocks(z, mask))
    first = blocks[blocks[:, 0] == 0][0]
    extra = torch.stack((first, torch.tensor([2, 5])))
    live = torch.cat((torch.ones(len(blocks), dtype=torch.bool), torch.zeros(2, dtype=torch.bool)))
    return torch.cat((blocks, extra)), live


@pytest.mark.parametrize("gate", GATES)
def test_update_by_row_with_gathered_measurements_is_the_padded_update(gate):
    """``by_row``: the per-block outputs come back as rows in the order of ``blocks``;
    scattered to their blocks (padding rows left out) they are the padded update's, and
    so are the gradients, with z given as the caller's gathered rows
    (``block_measurements``)."""
    ekf, mean, cov, z, mask = one_step()
    blocks, live = padded_rows(z, mask)
    gathered = z[blocks[:, 0], blocks[:, 1]].clone()
    gathered[~live] = 0.0  # padding rows' z is never read
    padded, padded_grads = run(ekf, mean, cov, z, mask, GATES[gate])
    rows, row_grads = run(
        ekf,
        mean,
        cov,
        z,
        mask,
        GATES[gate],
        blocks,
        live,
        block_measurements=gathered,
        by_row=True,
    )
    for name in FIELDS[:5]:
        torch.testing.assert_close(
            getattr(rows, name), getattr(padded, name), rtol=1e-12, atol=1e-12
        )
    sample, block = blocks[live].unbind(-1)
    for name in ("innovation", "innovation_cov", "used", "gated"):
        value, expected = getattr(rows, name), getattr(padded, name)
        assert value.shape == (len(blocks), 1) + expected.shape[2:], name
        scattered = torch.zeros_like(expected).index_put((sample, block), value[live, 0])
        torch.testing.assert_close(scattered, expected, rtol=1e-12, atol=1e-12, msg=name)
    for a, b in zip(padded_grads, row_grads):
        torch.testing.assert_close(b, a, rtol=1e-11, atol=1e-11)


def test_by_row_and_gathered_measurements_need_blocks_and_rows_of_their_shape():
    ekf, mean, cov, z, mask = one_step()
    blocks, live = padded_rows(z, mask)
    args = (mean, cov, ekf.sensors["camera"], ekf.measurement_noise["camera"].cholesky(), z)
    need = "by_row, block_measurements and slots need blocks"
    with pytest.raises(ValueError, match=need):
        update(*args, mask, by_row=True)
    with pytest.raises(ValueError, match=need):
        update(*args, mask, block_measurements=z[0])
    with pytest.raises(ValueError, match=need):
        update(*args, mask, slots=torch.zeros(len(blocks), dtype=torch.long), num_kept=6)
    with pytest.raises(
        ValueError, match=rf"block_measurements must have shape \({len(blocks)}, 3\).*got \(4, 3\)"
    ):
        update(*args, blocks=blocks, live=live, block_measurements=z[0, :4])


@pytest.mark.parametrize("samples", [4, 40])
def test_packed_blocks_lists_each_steps_measured_pairs_and_pads_for_compile(samples):
    """Without compile: each step's measured pairs. For compile, padded with dead rows:
    a run with few rows per step (4 samples) to one fixed size for every step, the first
    of FIXED_ROWS that holds its most; a larger run (40 samples, past FIXED_ROWS) to at
    least 2 rows, with N marked dynamic."""
    gen = torch.Generator().manual_seed(1)
    present = torch.rand(samples, 6, 7, generator=gen) < 0.3
    present[:, 2] = False  # a step where nothing is measured
    present[:, 3] = False
    present[1, 3, 5] = True  # a step with one block: padded for compile
    pack = [bool(present[:, t].any()) for t in range(6)]
    pack[4] = False  # a step that stays padded
    counts = [int(present[:, t].sum()) for t in range(6)]
    most = max(c for c, on in zip(counts, pack) if on)
    fixed_rows = next((n for n in core.FIXED_ROWS if most <= n), None)
    assert (fixed_rows is None) == (samples == 40)
    free = packed_blocks(present, pack)
    fixed = packed_blocks(present, pack, fixed=True)
    for t in range(6):
        if not pack[t]:
            assert free[t] == (None, None) and fixed[t] == (None, None)
            continue
        expected = torch.nonzero(present[:, t])
        blocks, live = free[t]
        assert live is None and torch.equal(blocks, expected)
        blocks, live = fixed[t]
        rows = fixed_rows or max(2, len(expected))
        assert blocks.shape == (rows, 2) and live.shape == (rows,)
        assert torch.equal(blocks[live], expected) and not live[len(expected) :].any()
        # One layout for every step (views of one buffer): one compiled graph.
        assert blocks.stride() == fixed[0][0].stride()
        # A dynamic N: one compiled step for every step's N; a fixed N is not marked.
        marks = {0} if fixed_rows is None else set()
        assert getattr(blocks, "_dynamo_dynamic_indices", set()) == marks
        assert getattr(live, "_dynamo_dynamic_indices", set()) == marks
    assert fixed[3][1].tolist() == [True] + [False] * (len(fixed[3][1]) - 1)
    assert packed_blocks(present, [False] * 6) == [(None, None)] * 6


@pytest.mark.parametrize("samples", [2, 40])
def test_a_run_without_padding_has_the_padded_runs_layout(samples):
    """Every packed step with at least 2 rows (for 2 samples exactly the fixed N of 8,
    for 40 past FIXED_ROWS): the run's own rows, unpadded and all live, in the layout of
    a run that pads a 1-row step (``nonzero``'s triples are column-major: views of them
    would compile another graph per layout and per run length)."""
    gen = torch.Generator().manual_seed(3)
    if samples == 2:
        present = torch.ones(samples, 5, 4, dtype=torch.bool)
    else:
        present = torch.rand(samples, 5, 4, generator=gen) < 0.5
    pack = [True] * 5
    counts = present.sum((0, 2)).tolist()
    assert min(counts) >= 2 and (set(counts) == {8} if samples == 2 else min(counts) > 32)
    fixed = packed_blocks(present, pack, fixed=True)
    other = present.clone()
    other[:, 0] = False
    other[0, 0, 0] = True  # a step with one row: padded
    padded = packed_blocks(other, pack, fixed=True)
    assert not padded[0][1].all()
    for t, (blocks, live) in enumerate(fixed):
        assert torch.equal(blocks, torch.nonzero(present[:, t])) and live.all()
        assert blocks.stride() == (2, 1) == padded[t][0].stride()
    with pytest.raises(ValueError, match=r"pack must have one entry per step.*\(2, 5, 4\).*got 4"):
        packed_blocks(present[:2], pack[:4], fixed=True)


def test_the_schedules_rows_are_each_steps_measurements_padded_with_zeros():
    """The compiled schedule's z rows: each step's measured blocks' z in the order of its
    pairs, zeros in the padding rows, for a run padded to a fixed N (one sample) and one
    with a dynamic N (60 samples), with an unpacked step's blocks left out."""
    gen = torch.Generator().manual_seed(2)
    for samples in (1, 60):
        z = torch.randn(samples, 5, 7, 3, generator=gen, dtype=torch.float64)
        mask = torch.rand(samples, 5, 7, generator=gen) < 0.4
        mask[:, 1] = False
        mask[0, 1, 3] = True  # one block only
        pack = [True, True, False, True, True]
        triples, entries = core.measured_rows(z, mask)
        steps = core._packed_steps(triples, entries, pack, fixed=True)
        for t, (blocks, live, rows, slots) in enumerate(steps):
            if not pack[t]:
                assert blocks is None and live is None and rows is None and slots is None
                continue
            b, k = blocks[live].unbind(-1)
            assert torch.equal(blocks[live], torch.nonzero(mask[:, t]))
            assert torch.equal(rows[live], z[b, t, k])
            assert not rows[~live].any() and not blocks[~live].any()


LAYOUTS = ["no mask", "mask", "mask, strided z", "mask, overflowing sum"]
# 12 blocks: a mask moves as int32 words where its rows are aligned words (also at a
# storage offset), as bools where not (a strided view, a misaligned offset); 9 blocks:
# as bools.
MASKS = ["plain", "at an offset", "misaligned", "a strided view"]


@pytest.mark.parametrize(
    "layout, blocks, mask_kind",
    [(layout, 9, "plain") for layout in LAYOUTS]
    + [("no mask", 12, "plain")]
    + [("mask", 12, kind) for kind in MASKS],
)
def test_measured_triples_are_the_measured_blocks_of_the_run(layout, blocks, mask_kind):
    """The schedule's (t, b, k) triples, which test finiteness only at the masked blocks,
    are exactly where :func:`measured_blocks` is true, in (t, b, k) order; a masked block
    with a non-finite entry is not measured. Finite entries whose sum overflows to inf
    (the quick test of all of them at once) are all measured."""
    gen = torch.Generator().manual_seed(2)
    z = torch.randn(5, 7, blocks, 3, generator=gen, dtype=torch.float64)
    z[0, 1, 2, 0] = float("nan")
    z[3, 6, 8, 2] = float("inf")
    z[z[..., 0] > 1.2] = float("nan")  # unmeasured blocks, some of them masked
    whole = torch.rand(6, 7, blocks + 4, generator=gen) < 0.5
    flat = whole[:, :, :blocks].contiguous()
    mask = {
        "plain": flat[:5],
        "at an offset": flat[1:],
        "misaligned": flat.view(-1)[1 : 1 + 5 * 7 * blocks].view(5, 7, blocks),
        "a strided view": whole[:5, :, 2 : blocks + 2],
    }[mask_kind]
    assert mask.is_contiguous() == (mask_kind != "a strided view")
    mask = None if layout == "no mask" else mask
    if mask is not None:
        mask[0, 1, 2] = mask[3, 6, 8] = True
    if layout == "mask, strided z":
        z = z.transpose(0, 1).contiguous().transpose(0, 1)
        assert not z.is_contiguous()
    if layout == "mask, overflowing sum":
        # Every masked entry finite and huge: their sum overflows to inf.
        z = torch.where(mask[..., None], torch.full_like(z, 1.7e308), z)
        assert torch.isinf(z[mask].sum()) and torch.isfinite(z[mask]).all()
    expected = torch.nonzero(measured_blocks(z, mask).transpose(0, 1))
    assert torch.equal(core.measured_triples(z, mask), expected)
    assert 0 < len(expected) < z[..., 0].numel()
    triples, rows = core.measured_rows(z, mask)
    t, b, k = triples.unbind(-1)
    assert torch.equal(triples, expected) and torch.equal(rows, z[b, t, k])


@pytest.mark.parametrize("compiled", [False, True])
def test_schedule_returns_a_many_block_sensor_by_row_and_the_filter_scatters_it(compiled):
    """The camera's information-form updates all run packed, so its steps return their
    per-block outputs by row; the schedule's triples and live flags put them back: the
    masks, innovations and S equal the padded form's (the covariance form unpacks every
    step itself), with ``compile_step``'s padding rows too (left out by ``real``); a step
    with nothing measured returns no rows."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=8)
    data["mask_camera"][:, 2] = False  # a step without measurements
    # A step with one measured block (padded when compiled: to the run's fixed N).
    data["mask_camera"][1:, 5] = False
    seen = torch.nonzero(measured_blocks(data["meas_camera"][0, 5], data["mask_camera"][0, 5]))
    data["mask_camera"][0, 5, seen[1:, 0]] = False
    z = {"camera": data["meas_camera"]}
    masks = {"camera": data["mask_camera"]}
    with core.temporarily(ekf, compile_step=compiled):
        plan = ekf.update_schedule(z, masks, ("camera",))["camera"]
    assert plan.triples is not None and plan.blocks[2] is None and plan.kept[2] == 0
    assert torch.equal(plan.triples, core.measured_triples(z["camera"], masks["camera"]))
    if compiled:
        assert plan.real is not None and (~plan.real).sum() > 0
        rows = len(plan.blocks[0])
        assert rows in core.FIXED_ROWS and {len(b) for b in plan.blocks if b is not None} == {rows}
        assert plan.live[5].tolist() == [True] + [False] * (rows - 1)
    assert ekf.update_schedule(z, masks, ("camera",), "covariance")["camera"].triples is None
    by_row = run_camera(ekf, data)
    unpacked = run_camera(ekf, data, update_form="covariance")
    assert by_row.masks["camera"][:, 5].sum() == 1
    for name in ("masks", "innovations", "innovation_covs"):
        torch.testing.assert_close(
            getattr(by_row, name)["camera"], getattr(unpacked, name)["camera"], rtol=0, atol=1e-10
        )


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("layout", ["mask", "mask with a masked NaN", "NaN, no mask"])
def test_the_used_mask_is_the_measured_mask_less_the_unused_rows(monkeypatch, compiled, layout):
    """``used_blocks`` starts from the schedule's mask of the measured blocks and clears
    the blocks of the unused rows (``compile_step``'s padding rows left out), without
    scattering every row: the scatter of the rows' flags, with every row used, one unused
    or a third; blocks that the mask names but a NaN leaves out take the scatter."""
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=8)
    data["mask_camera"][1:, 5] = False  # one measured block at step 5: padding when compiled
    z, mask = data["meas_camera"].clone(), data["mask_camera"].clone()
    if layout != "mask":
        b, t, k = torch.nonzero(mask)[3]
        z[b, t, k, 1] = float("nan")
    masks = {"camera": mask}
    if layout == "NaN, no mask":
        z, masks = torch.where(mask[..., None], z, float("nan")), {}
    with core.temporarily(ekf, compile_step=compiled):
        plan = ekf.update_schedule({"camera": z}, masks, ("camera",))["camera"]
    assert plan.triples is not None and (plan.real is not None) == compiled
    expected = measured_blocks(z, masks.get("camera"))
    assert (plan.measured is None) == (layout == "mask with a masked NaN")
    if plan.measured is not None:
        assert torch.equal(plan.measured, expected)
    shape = mask.shape
    num_rows = len(plan.triples) if plan.real is None else len(plan.real)
    real = torch.ones(num_rows, dtype=torch.bool) if plan.real is None else plan.real
    one = torch.zeros(num_rows, dtype=torch.bool)
    one[torch.nonzero(real)[7, 0]] = True
    third = torch.rand(num_rows, generator=torch.Generator().manual_seed(0)) < 1 / 3
    for unused in (torch.zeros_like(one), one, third):
        used = (real & ~unused)[:, None]  # padding rows are never used
        scattered = core.scatter_rows(used, plan, shape)
        assert scattered.sum() == used[real].sum() and (scattered <= expected).all()
        with monkeypatch.context() as patch:
            if plan.measured is not None:
                patch.setattr(core, "scatter_rows", None)  # must not scatter every row
            got = core.used_blocks(used, plan, shape)
        assert torch.equal(got, scattered) and got.is_contiguous()
        assert got.data_ptr() not in (mask.data_ptr(), z.data_ptr())


@pytest.mark.parametrize(
    "form, packs", [("auto", True), ("information", True), ("covariance", False)]
)
def test_filter_packs_the_information_form_of_a_many_block_sensor(monkeypatch, form, packs):
    seen = []
    original = core.update

    def spy(*args, blocks=None, **kw):
        seen.append(blocks is not None)
        return original(*args, blocks=blocks, **kw)

    monkeypatch.setattr(core, "update", spy)
    ekf = camera_filter()
    data = camera_data(ekf, batch=3, steps=6)
    run_camera(ekf, data, update_form=form)
    assert seen and all(s == packs for s in seen)


def test_bad_blocks_and_live_are_named():
    ekf, mean, cov, z, mask = one_step()
    blocks = torch.nonzero(measured_blocks(z, mask))
    args = (mean, cov, ekf.sensors["camera"], ekf.measurement_noise["camera"].cholesky(), z)
    with pytest.raises(ValueError, match=r"blocks must have shape \(\*, 2\)"):
        update(*args, blocks=blocks[:, :1])
    with pytest.raises(TypeError, match="blocks must be an int64 or int32 tensor, got torch.float"):
        update(*args, blocks=blocks.double())
    with pytest.raises(ValueError, match=rf"live must have shape \({len(blocks)}\) .*got \(3,\)"):
        update(*args, blocks=blocks, live=torch.ones(3, dtype=torch.bool))
    with pytest.raises(TypeError, match="live must be a bool tensor, got torch.int64"):
        update(*args, blocks=blocks, live=torch.ones(len(blocks), dtype=torch.long))


def test_compiled_slot_sums_are_the_scatter_add_and_what_compiled_code_runs():
    """BlockRows with slots: compiled, each row goes to its own slot of a (B, S) buffer
    summed over S — index_add's per-sample sums (a sample with no rows gets zeros).
    Slots that collide lose rows there (so the compiled sums are the slots'), and eager
    ignores the slots (index_add)."""
    gen = torch.Generator().manual_seed(0)
    counts = [3, 0, 1, 5, 2]
    sample = torch.repeat_interleave(torch.arange(5), torch.tensor(counts))
    ranks = torch.cat([torch.arange(c) for c in counts])
    x = torch.randn(len(sample), 3, 3, generator=gen, dtype=torch.float64)
    expected = torch.zeros(5, 3, 3, dtype=torch.float64).index_add(0, sample, x)
    assert expected[1].abs().max() == 0

    def sums(x, sample, slot):
        return core.BlockRows(5, sample, slot, max(counts)).to_samples(x)

    compiled = torch.compile(sums, fullgraph=True)
    torch.testing.assert_close(compiled(x, sample, ranks), expected, rtol=1e-14, atol=1e-14)
    colliding = torch.zeros_like(ranks)
    assert not torch.allclose(compiled(x, sample, colliding), expected)
    torch.testing.assert_close(sums(x, sample, colliding), expected, rtol=0, atol=0)


@pytest.mark.parametrize("case", ["eager", "compiled", "compiled, padded", "compiled, one thread"])
def test_the_compiled_schedule_gives_each_row_its_rank_within_its_sample(case, threads):
    """With ``compile_step`` on two threads and no padding rows, each step's slots are
    its rows' ranks among their sample's rows (counted here one row at a time), below
    the step's K'; eager, with padding rows (which are sample 0's) or on one thread
    (plain adds, no atomics), there are none."""
    threads(1 if case.endswith("one thread") else 2)
    ekf = camera_filter()
    data = camera_data(ekf, batch=3 if case.endswith("padded") else 60, steps=6)
    z, masks = {"camera": data["meas_camera"]}, {"camera": data["mask_camera"]}
    with core.temporarily(ekf, compile_step=case != "eager"):
        plan = ekf.update_schedule(z, masks, ("camera",))["camera"]
    assert all(b is not None for b in plan.blocks)
    if case != "compiled":
        assert plan.slots == [None] * 6
        assert (plan.real is not None) == (case == "compiled, padded")
        return
    assert plan.real is None
    for blocks, slots, kept in zip(plan.blocks, plan.slots, plan.kept):
        seen: dict[int, int] = {}
        expected = []
        for b in blocks[:, 0].tolist():
            expected.append(seen.get(b, 0))
            seen[b] = expected[-1] + 1
        assert slots.tolist() == expected and max(expected) < kept
        assert max(seen.values()) > 1  # some sample has several rows


def test_bad_slots_are_named():
    ekf, mean, cov, z, mask = one_step()
    blocks = torch.nonzero(measured_blocks(z, mask))
    args = (mean, cov, ekf.sensors["camera"], ekf.measurement_noise["camera"].cholesky(), z)
    ranks = torch.zeros(len(blocks), dtype=torch.long)
    with pytest.raises(ValueError, match=rf"slots must have shape \({len(blocks)}\) .*got \(3,\)"):
        update(*args, blocks=blocks, slots=ranks[:3], num_kept=6)
    with pytest.raises(TypeError, match="slots must be an int64 or int32 tensor, got torch.float"):
        update(*args, blocks=blocks, slots=ranks.double(), num_kept=6)
    with pytest.raises(ValueError, match="slots needs num_kept"):
        update(*args, blocks=blocks, slots=ranks)
