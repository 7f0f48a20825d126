"""The packed update's model call, ``predict_rows``: the model at N rows of a batch of
states. It must be ``predict`` at the gathered states exactly (values, validity,
gradients), eagerly and compiled, on planar and 3-D frames; the planar frame's shared
terms must be the ones its rows would compute; and ``computed_once`` must make the
compiled code compute a shared value once instead of in every reader."""

import pytest
import torch
from helpers import camera_filter, ring_landmarks
from test_stereo import camera as stereo_camera
from test_stereo import random_states

from torchekf.frames import PlanarFrame, SE3Frame
from torchekf.inductor_hints import computed_once
from torchekf.lie_spaces import SE3Space
from torchekf.models import PinholeDepthCamera, PinholeIntrinsics
from torchekf.models.range_bearing import RangeBearingSensor

SAMPLE = torch.tensor([0, 0, 2, 3, 3, 3, 1])
INDEX = torch.tensor([[0], [4], [2], [1], [5], [7], [3]])


def planar_states(batch: int = 4, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, 3, generator=gen)
    x[:, 2] = (torch.rand(batch, generator=gen) * 2 - 1) * torch.pi
    return x


MODELS = ("planar camera", "planar range-bearing", "SE(3) stereo")


def models():
    """(name, model, states (4, n)): planar camera and range-bearing, 3-D stereo."""
    return [
        ("planar camera", camera_filter(num_landmarks=12).sensors["camera"], planar_states()),
        ("planar range-bearing", RangeBearingSensor(ring_landmarks(12)[:, :2]), planar_states()),
        ("SE(3) stereo", stereo_camera(), random_states((4,), SE3Space())),
    ]


def outputs_and_gradients(fn, model, state):
    """``fn(state)``'s (z, H, valid) and the gradients of a weighted sum of z and H with
    respect to the state and the model's parameters."""
    state = state.detach().requires_grad_()
    params = [p for p in model.parameters() if p.requires_grad]
    z, jac, valid = fn(state)
    loss = (z * torch.arange(z.numel()).view_as(z).sin()).sum() + jac.pow(2).sum()
    return (z, jac, valid), torch.autograd.grad(loss, [state, *params])


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("case", range(3), ids=MODELS)
def test_predict_rows_is_predict_at_the_gathered_states(case, compiled):
    # Without gradients the rows share their sample's terms; with gradients each row
    # computes its own, so that the gradients are predict's bit for bit (eager).
    _, model, state = models()[case]

    def rows(x):
        return model.predict_rows(x, SAMPLE, INDEX)

    def gathered(x):
        return model.predict(x[SAMPLE], INDEX)

    run = torch.compile(rows) if compiled else rows
    with torch.no_grad():
        got, want = run(state), gathered(state)
    recorded = outputs_and_gradients(run, model, state)
    expected = outputs_and_gradients(gathered, model, state)
    pairs = [*zip(got, want), *zip(recorded[0], expected[0]), *zip(recorded[1], expected[1])]
    for a, b in pairs:
        assert a.shape == b.shape
        if compiled:
            # Inductor may order a sum's terms differently from eager.
            scale = max(1.0, float(b.detach().abs().max())) if b.is_floating_point() else 1.0
            assert torch.allclose(a.double(), b.double(), rtol=1e-12, atol=1e-12 * scale)
        else:
            assert torch.equal(a, b)


def test_rows_share_their_samples_terms_only_without_gradients(monkeypatch):
    _, model, state = models()[0]
    calls = []
    original = type(model.frame).shared_terms

    def counted(frame, x):
        calls.append(x.shape)
        return original(frame, x)

    monkeypatch.setattr(type(model.frame), "shared_terms", counted)
    with torch.no_grad():
        model.predict_rows(state, SAMPLE, INDEX)
    assert calls == [state.shape]
    model.predict_rows(state.requires_grad_(), SAMPLE, INDEX)
    assert calls == [state.shape]


def test_a_subclass_that_overrides_predict_keeps_it_in_its_rows():
    class Shifted(PinholeDepthCamera):
        def predict(self, state, index=None):
            z, jac, valid = super().predict(state, index)
            return z + 1.0, jac, valid

    cam = Shifted(ring_landmarks(6), PinholeIntrinsics(500.0, 500.0, 320.0, 240.0))
    state = planar_states()
    sample, index = SAMPLE[:3], INDEX[:3] % 6
    z, _, _ = cam.predict_rows(state, sample, index)
    assert torch.equal(z, cam.predict(state[sample], index)[0])
    assert torch.equal(z, PinholeDepthCamera.predict(cam, state[sample], index)[0] + 1.0)


def test_the_planar_frames_shared_terms_are_its_rotation():
    frame = PlanarFrame()
    state = planar_states(5)
    points = ring_landmarks(3)
    terms = frame.shared_terms(state)
    assert torch.equal(terms, torch.stack((state[:, 2].cos(), state[:, 2].sin()), -1))
    for got, want in zip(frame.to_body(state, points, terms), frame.to_body(state, points)):
        assert torch.equal(got, want)
    with pytest.raises(ValueError, match=r"terms must have shape \(5, 2\).*got \(5, 3\)"):
        frame.to_body(state, points, torch.zeros(5, 3))


def test_an_se3_frame_has_no_shared_terms_and_refuses_some():
    frame = SE3Frame()
    state = random_states((2,), SE3Space())
    assert frame.shared_terms(state) is None
    with pytest.raises(ValueError, match="no shared terms"):
        frame.to_body(state, ring_landmarks(3), torch.zeros(2, 2))


def test_computed_once_is_the_value_eagerly_and_in_compiled_code():
    theta = torch.linspace(-3.0, 3.0, 7, requires_grad=True)
    assert computed_once(theta) is theta

    def f(x):
        terms = computed_once(torch.stack((x.cos(), x.sin()), -1))
        return terms.index_select(0, torch.tensor([0, 3, 3, 6])).prod(-1)

    got = torch.compile(f)(theta)
    want = (theta.cos() * theta.sin())[[0, 3, 3, 6]]
    assert torch.equal(got, want)
    (grad,) = torch.autograd.grad(got.sum(), theta)
    (want_grad,) = torch.autograd.grad(want.sum(), theta)
    assert torch.allclose(grad, want_grad, rtol=1e-14, atol=0)


def _generated_code(fn, *args) -> str:
    from torch._inductor.utils import run_and_get_code

    torch._dynamo.reset()
    _, code = run_and_get_code(torch.compile(fn), *args)
    return "\n".join(code)


def test_computed_once_makes_compiled_code_store_a_shared_value():
    # Each of 9 outputs per row reads cos θ of its row's sample. Inlined, the generated
    # loop over the (200, 9) outputs computes cos in every output; stored, one loop
    # writes the 64 samples' cosines into a buffer of their own that the rows read.
    theta = torch.linspace(-3.0, 3.0, 64)
    sample = torch.arange(200) % 64
    weights = torch.arange(1.0, 10.0)

    def rows(x, shared):
        c = x.cos()
        c = computed_once(c) if shared else c
        return c.index_select(0, sample)[:, None] * weights + weights.sqrt()

    per_sample = "empty_strided_cpu((64, ), (1, )"
    assert per_sample not in _generated_code(lambda x: rows(x, False), theta)
    assert per_sample in _generated_code(lambda x: rows(x, True), theta)
    # Vectorised and scalar cosines may differ in the last bit.
    got = torch.compile(lambda x: rows(x, True))(theta)
    assert torch.allclose(got, rows(theta, False), rtol=1e-6, atol=1e-6)
