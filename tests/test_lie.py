"""Cross-cutting tests for torchekf.lie: exports, docstrings, batching, vmap, gradcheck."""

import inspect
import math

import numpy as np
import pytest
import torch
from torch.func import jacfwd, vmap

import torchekf.lie as lie
from torchekf.lie import quaternion, se2, se3, so2, so3

D = torch.float64
MODULES = {"so2": so2, "se2": se2, "so3": so3, "se3": se3, "quaternion": quaternion}
BATCH = (3, 2)


def _rotvecs(g: torch.Generator, batch: tuple[int, ...]) -> torch.Tensor:
    """Random rotation vectors with the singular cases 0, 1e-9 and pi - 1e-7 mixed in, so that
    every torch.where branch is exercised inside one batch."""
    phi = torch.randn(*batch, 3, generator=g, dtype=D)
    flat = phi.view(-1, 3)
    a = flat[-1] / flat[-1].norm()
    flat[0] = 0.0
    if flat.shape[0] > 2:
        flat[1] = 1e-9 * a
        flat[2] = (math.pi - 1e-7) * a
    return phi


def make_inputs(kind: str, g: torch.Generator, batch: tuple[int, ...]) -> torch.Tensor:
    if kind == "phi":
        return _rotvecs(g, batch)
    if kind == "R":
        return so3.exp(_rotvecs(g, batch))
    if kind == "p3":
        return torch.randn(*batch, 3, generator=g, dtype=D)
    if kind == "xi6":
        return torch.cat([torch.randn(*batch, 3, generator=g, dtype=D), _rotvecs(g, batch)], -1)
    if kind == "T":
        return se3.exp(make_inputs("xi6", g, batch))
    if kind == "theta":
        th = 4 * torch.randn(*batch, generator=g, dtype=D)
        th.view(-1)[0] = 0.0
        return th
    if kind == "R2":
        return so2.exp(make_inputs("theta", g, batch))
    if kind == "xi3":
        xi = torch.randn(*batch, 3, generator=g, dtype=D)
        xi.view(-1, 3)[0, 2] = 0.0
        return xi
    if kind == "T2":
        return se2.exp(make_inputs("xi3", g, batch))
    if kind == "p2":
        return torch.randn(*batch, 2, generator=g, dtype=D)
    if kind == "q":
        return quaternion.normalize(torch.randn(*batch, 4, generator=g, dtype=D))
    if kind == "u":
        return _rotvecs(g, batch) / 2
    raise KeyError(kind)


CASES = {
    so3.hat: ["phi"],
    so3.vee: ["R"],  # vee of any 3x3 matrix just picks entries
    so3.exp: ["phi"],
    so3.log: ["R"],
    so3.left_jacobian: ["phi"],
    so3.right_jacobian: ["phi"],
    so3.left_jacobian_inverse: ["phi"],
    so3.right_jacobian_inverse: ["phi"],
    so3.compose: ["R", "R"],
    so3.inverse: ["R"],
    so3.act: ["R", "p3"],
    so3.adjoint: ["R"],
    so3.orthonormalize: ["R"],
    se3.hat: ["xi6"],
    se3.vee: ["T"],
    se3.exp: ["xi6"],
    se3.log: ["T"],
    se3.adjoint: ["T"],
    se3.curly_hat: ["xi6"],
    se3.left_jacobian: ["xi6"],
    se3.right_jacobian: ["xi6"],
    se3.left_jacobian_inverse: ["xi6"],
    se3.right_jacobian_inverse: ["xi6"],
    se3.compose: ["T", "T"],
    se3.inverse: ["T"],
    se3.act: ["T", "p3"],
    se3.from_rotation_translation: ["R", "p3"],
    se3.rotation: ["T"],
    se3.translation: ["T"],
    so2.hat: ["theta"],
    so2.vee: ["R2"],
    so2.exp: ["theta"],
    so2.log: ["R2"],
    so2.wrap_angle: ["theta"],
    so2.compose: ["R2", "R2"],
    so2.inverse: ["R2"],
    se2.hat: ["xi3"],
    se2.vee: ["T2"],
    se2.exp: ["xi3"],
    se2.log: ["T2"],
    se2.adjoint: ["T2"],
    se2.compose: ["T2", "T2"],
    se2.inverse: ["T2"],
    se2.act: ["T2", "p2"],
    quaternion.multiply: ["q", "q"],
    quaternion.conjugate: ["q"],
    quaternion.inverse: ["q"],
    quaternion.normalize: ["q"],
    quaternion.exp: ["u"],
    quaternion.log: ["q"],
    quaternion.to_rotation_matrix: ["q"],
    quaternion.from_rotation_matrix: ["R"],
    quaternion.rotate: ["q", "p3"],
}
PUBLIC = [
    pytest.param(getattr(mod, name), id=f"{mname}.{name}")
    for mname, mod in MODULES.items()
    for name in mod.__all__
]


def test_package_exports():
    assert sorted(lie.__all__) == sorted(MODULES)
    for name, mod in MODULES.items():
        assert getattr(lie, name) is mod


@pytest.mark.parametrize("fn", PUBLIC)
def test_every_public_function_is_covered_and_documented(fn):
    assert fn in CASES, "add the function to CASES so that batching/vmap is tested"
    doc = inspect.getdoc(fn) or ""
    assert "Args:" in doc and "Returns:" in doc and "shape" in doc
    hints = inspect.get_annotations(fn)
    assert "return" in hints and len(hints) == len(inspect.signature(fn).parameters) + 1


def _case_inputs(fn, batch):
    g = torch.Generator().manual_seed(1234)
    return [make_inputs(kind, g, batch) for kind in CASES[fn]]


@pytest.mark.parametrize("fn", PUBLIC)
def test_batched_equals_per_sample_loop(fn):
    args = _case_inputs(fn, BATCH)
    out = fn(*args)
    for idx in np.ndindex(*BATCH):
        single = fn(*(a[idx] for a in args))
        torch.testing.assert_close(out[idx], single, rtol=0, atol=1e-12)
    # unbatched inputs give unbatched outputs of the same trailing shape
    assert fn(*(a[(0,) * len(BATCH)] for a in args)).shape == out.shape[len(BATCH) :]


@pytest.mark.parametrize("fn", PUBLIC)
def test_vmap_equals_batched_call(fn):
    args = [a.reshape(-1, *a.shape[len(BATCH) :]) for a in _case_inputs(fn, BATCH)]
    torch.testing.assert_close(vmap(fn)(*args), fn(*args), rtol=0, atol=1e-12)
    # nested vmap over the original 2 batch dims
    args2 = _case_inputs(fn, BATCH)
    torch.testing.assert_close(vmap(vmap(fn))(*args2), fn(*args2), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "fn",
    [
        so3.exp,
        so3.left_jacobian,
        so3.right_jacobian_inverse,
        lambda p: so3.log(so3.exp(p)),
        lambda p: quaternion.from_rotation_matrix(so3.exp(p)),
        lambda p: quaternion.log(quaternion.exp(p)),
        lambda p: se3.right_jacobian(torch.cat([p, p.flip(-1)], -1)),
        lambda p: se3.log(se3.exp(torch.cat([p.flip(-1), p], -1))),
    ],
)
def test_vmap_jacfwd_finite_at_singular_points(fn):
    phi = _rotvecs(torch.Generator().manual_seed(0), (4,))
    jac = vmap(jacfwd(fn))(phi)
    assert torch.isfinite(jac).all()


def test_gradcheck_exp_log():
    phi = torch.tensor([0.3, -0.8, 1.1], dtype=D, requires_grad=True)
    R = so3.exp(phi).detach().requires_grad_(True)
    xi = torch.tensor([0.5, -1.0, 2.0, 0.3, -0.8, 1.1], dtype=D, requires_grad=True)
    T = se3.exp(xi).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(so3.exp, (phi,))
    assert torch.autograd.gradcheck(so3.log, (R,))
    assert torch.autograd.gradcheck(se3.exp, (xi,))
    assert torch.autograd.gradcheck(se3.log, (T,))
    assert torch.autograd.gradcheck(so3.right_jacobian, (phi,))
    assert torch.autograd.gradcheck(se3.left_jacobian, (xi,))
    assert torch.autograd.gradcheck(quaternion.from_rotation_matrix, (R,))
    # near-pi branch of log
    R_pi = so3.exp((math.pi - 1e-3) * phi.detach() / phi.detach().norm()).requires_grad_(True)
    assert torch.autograd.gradcheck(so3.log, (R_pi,))


def test_float32_is_supported():
    phi = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3], [0.0, 0.0, 3.1]], dtype=torch.float32)
    R = so3.exp(phi)
    assert R.dtype == torch.float32
    torch.testing.assert_close(so3.log(R), phi, rtol=0, atol=1e-5)
    xi = torch.cat([torch.ones_like(phi), phi], -1)
    torch.testing.assert_close(se3.log(se3.exp(xi)), xi, rtol=0, atol=1e-5)
