"""The model contract, checked for every built-in model: the registry, not a hand-kept list.

For every class of ``MotionModel.registry`` ∪ ``ObservationModel.registry`` (every module
of the package imported first, so a model added anywhere in ``torchekf`` is in the
registry), with its example from ``tests/conformance_examples.py``:

* the hand-computed case (1e-12);
* the analytic Jacobian against the generic autodiff path and central differences in
  the tangent space (1e-7), and the ``index`` / ``predict`` paths of sensors; for
  landmark sensors H_m against autodiff and differences w.r.t. the landmarks, and the
  mapping function (``lift`` ∘ h = identity to 1e-10, G_x and G_z to 1e-7);
* a batch (2, 3) gives what a loop over its samples gives;
* the spec round trip through YAML and the registry is bit-exact (outputs, Jacobians,
  state dict, spec);
* float32 models give finite values and Jacobians close to float64;
* with every learnable value perturbed, the calibration is in the report, the YAML, the
  safetensors, and reloads bit for bit with the filter's outputs.
"""

from __future__ import annotations

import importlib
import pkgutil

import pytest
import torch
import yaml
from conformance_examples import EXAMPLES
from helpers import central_difference
from safetensors.torch import load_file
from torch.func import jacfwd, vmap

import torchekf
from torchekf.filter import ExtendedKalmanFilter
from torchekf.io import export_params, load_params
from torchekf.models import LandmarkSensor, MotionModel, ObservationModel
from torchekf.noise import DiagonalCovariance
from torchekf.report import named_calibration, parameter_values
from torchekf.sim import simulate
from torchekf.spec import _build_model, default_dtype

for _module in pkgutil.walk_packages(torchekf.__path__, "torchekf."):
    importlib.import_module(_module.name)

REGISTRY = {**MotionModel.registry, **ObservationModel.registry}
NAMES = sorted(REGISTRY)
LANDMARK_SENSORS = [n for n in NAMES if issubclass(REGISTRY[n], LandmarkSensor)]
JAC_TOL = {"rtol": 1e-7, "atol": 1e-7}
EXACT = {"rtol": 0.0, "atol": 0.0}


def is_motion(model) -> bool:
    return isinstance(model, MotionModel)


def random_states(name: str, model, batch: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    """States ``(*batch, n)``: the example's nominal state ⊕ spread · N(0, I)."""
    example = EXAMPLES[name]
    gen = torch.Generator().manual_seed(seed)
    space = model.state_space
    delta = example.spread * torch.randn(*batch, space.tangent_dim, generator=gen)
    return space.retract(example.state().expand(*batch, -1), delta)


def random_controls(name: str, batch: tuple[int, ...], seed: int = 1) -> torch.Tensor:
    """Controls ``(*batch, du)`` around the example's nominal control."""
    gen = torch.Generator().manual_seed(seed)
    control = EXAMPLES[name].control()
    return control + 0.05 * torch.randn(*batch, control.shape[-1], generator=gen)


def inputs(name: str, model, batch: tuple[int, ...]) -> tuple:
    """``(x,)`` for a sensor, ``(x, u, dt)`` for a motion model."""
    x = random_states(name, model, batch)
    if is_motion(model):
        return x, random_controls(name, batch), EXAMPLES[name].dt
    return (x,)


def autodiff_jacobian(model, args: tuple):
    if is_motion(model):
        return MotionModel.jacobian(model, *args)
    return ObservationModel._autodiff_jacobian(model, *args)


def finite_difference_jacobian(model, args: tuple, eps: float = 1e-6) -> torch.Tensor:
    """∂ local(y(x), y(x ⊕ δ))/∂δ by central differences (y = f(·, u, τ) or h)."""
    space = model.state_space
    out_space = space if is_motion(model) else model.measurement_space
    x, rest = args[0], args[1:]
    y0 = model(*args)

    def moved(delta: torch.Tensor) -> torch.Tensor:
        return out_space.local(y0, model(space.retract(x, delta), *rest))

    return central_difference(moved, x.new_zeros(*x.shape[:-1], space.tangent_dim), eps)


def block_diagonal(jac: torch.Tensor) -> torch.Tensor:
    """``(B, K, a, K, b)`` → the blocks ``(B, K, a, b)`` of k w.r.t. k; asserts that block
    k does not depend on the inputs of any other block."""
    blocks = jac.diagonal(dim1=1, dim2=3).permute(0, 3, 1, 2)
    off = jac.clone()
    k = torch.arange(jac.shape[1])
    off[:, k, :, k] = 0.0
    assert torch.equal(off, torch.zeros_like(off)), "a block depends on another's input"
    return blocks


def perturb_parameters(model, seed: int = 3) -> None:
    """Move every learnable parameter by 1e-2 · N(0, 1) (a trained model)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            param.add_(0.01 * torch.randn(param.shape, generator=gen))


def run(ekf, data):
    return ekf(
        data["controls"],
        {"sensor": data["meas_sensor"]},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {"sensor": data["mask_sensor"]},
    )


def calibration_by_key(ekf) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{c.name}": c.value.detach() for prefix, c in named_calibration(ekf)}


# --- the registry --------------------------------------------------------------------


def test_every_registered_model_has_an_example():
    assert not set(NAMES) - set(EXAMPLES), "registered models without a conformance example"
    assert not set(EXAMPLES) - set(NAMES), "examples of classes that are not registered"
    assert len(NAMES) >= 24 and "RangeBearingSensor" in NAMES and "IMU" in NAMES


@pytest.mark.parametrize("name", NAMES)
def test_example_builds_the_class_with_every_calibration_value_learnable(name):
    model = EXAMPLES[name].build()
    assert type(model) is REGISTRY[name]
    for calib in model.calibration():
        assert calib.learnable, f"{name}.{calib.name} is not learnable in the example"


# --- values and Jacobians ------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_hand_computed_case(name):
    model = EXAMPLES[name].build()
    args, expected = EXAMPLES[name].hand()
    torch.testing.assert_close(model(*args), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_analytic_jacobian_matches_autodiff_and_differences(name):
    model = EXAMPLES[name].build()
    args = inputs(name, model, (4,))
    value, jac = model.jacobian(*args)
    auto_value, auto_jac = autodiff_jacobian(model, args)
    d = model.state_space.tangent_dim
    torch.testing.assert_close(value, model(*args), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(auto_value, value, rtol=1e-12, atol=1e-12)
    assert jac.shape[-1] == d and jac.shape == auto_jac.shape
    torch.testing.assert_close(jac, auto_jac, **JAC_TOL)
    fd = finite_difference_jacobian(model, args)
    torch.testing.assert_close(jac, fd, **JAC_TOL)
    if not is_motion(model):
        x = args[0]
        assert model.valid(x).all(), "the example's random states must be valid"
        # As the filter asks: the first K' ≤ K of a permutation of the blocks per sample.
        gen = torch.Generator().manual_seed(2)
        perms = [torch.randperm(model.num_landmarks, generator=gen) for _ in range(4)]
        index = torch.stack(perms)[:, : min(2, model.num_landmarks)]
        z_i, h_i = model.jacobian(x, index)
        rows = torch.arange(4)[:, None]
        torch.testing.assert_close(z_i, value[rows, index], **EXACT)
        torch.testing.assert_close(h_i, jac[rows, index], **EXACT)
        z_p, h_p, valid_p = model.predict(x, index)
        torch.testing.assert_close(z_p, z_i, **EXACT)
        torch.testing.assert_close(h_p, h_i, **EXACT)
        assert torch.equal(valid_p, model.valid(x, index))


@pytest.mark.parametrize("name", LANDMARK_SENSORS)
def test_landmark_jacobian_and_mapping_function(name):
    model = EXAMPLES[name].build()
    space = model.state_space
    x = random_states(name, model, (3,))
    z, h_x, h_m, valid = model.measure(x)
    torch.testing.assert_close(z, model(x), **EXACT)
    torch.testing.assert_close(h_x, model.jacobian(x)[1], **EXACT)
    assert valid.all()
    # Per-sample landmarks (as EKF-SLAM passes its states): H_m w.r.t. them.
    gen = torch.Generator().manual_seed(5)
    points = model.landmarks + 0.1 * torch.randn(3, *model.landmarks.shape, generator=gen)
    z, h_x, h_m, _ = model.measure(x, points)
    zspace = model.measurement_space

    def moved(x1, m0, m):
        z0 = model.measure(x1, m0, landmark_jacobian=False)[0]
        return zspace.local(z0, model.measure(x1, m, landmark_jacobian=False)[0])

    auto = vmap(lambda x1, m1: jacfwd(lambda m: moved(x1, m1, m))(m1))(x, points)
    auto = block_diagonal(auto)
    torch.testing.assert_close(h_m, auto, **JAC_TOL)
    fd = central_difference(lambda m: zspace.local(z, model.measure(x, m)[0]), points)
    torch.testing.assert_close(h_m, fd, **JAC_TOL)
    # The mapping function g(x, z), where the projection has an inverse.
    if not model.has_inverse:
        with pytest.raises(NotImplementedError, match="no inverse"):
            model.lift(x, model(x))
        return
    z = model(x)
    m, g_x, g_z = model.lift(x, z)
    torch.testing.assert_close(m, model.landmarks.expand_as(m), rtol=0, atol=1e-10)
    torch.testing.assert_close(model.inverse(x, z), m, **EXACT)
    zero = x.new_zeros(x.shape[0], space.tangent_dim)
    auto_x = vmap(
        lambda x1, z1: jacfwd(lambda d: model.lift(space.retract(x1, d), z1)[0])(zero[0])
    )(x, z)
    fd_x = central_difference(lambda d: model.lift(space.retract(x, d), z)[0], zero)
    torch.testing.assert_close(g_x, auto_x, **JAC_TOL)
    torch.testing.assert_close(g_x, fd_x, **JAC_TOL)
    auto_z = block_diagonal(vmap(lambda x1, z1: jacfwd(lambda w: model.lift(x1, w)[0])(z1))(x, z))
    fd_z = central_difference(lambda w: model.lift(x, w)[0], z)
    torch.testing.assert_close(g_z, auto_z, **JAC_TOL)
    torch.testing.assert_close(g_z, fd_z, **JAC_TOL)


@pytest.mark.parametrize("name", NAMES)
def test_batch_equals_loop_over_samples(name):
    model = EXAMPLES[name].build()
    args = inputs(name, model, (2, 3))
    value, jac = model.jacobian(*args)
    assert value.shape[:2] == (2, 3) and jac.shape[:2] == (2, 3)
    forward = model(*args)
    for i in range(2):
        for j in range(3):
            one = tuple(a[i, j] if isinstance(a, torch.Tensor) else a for a in args)
            v1, j1 = model.jacobian(*one)
            torch.testing.assert_close(model(*one), forward[i, j], rtol=1e-14, atol=1e-14)
            torch.testing.assert_close(v1, value[i, j], rtol=1e-14, atol=1e-14)
            torch.testing.assert_close(j1, jac[i, j], rtol=1e-14, atol=1e-14)


# --- specs, dtypes, export -----------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_spec_round_trip_is_bit_exact(name):
    model = EXAMPLES[name].build()
    spec = model.spec()
    base = MotionModel if is_motion(model) else ObservationModel
    plain = yaml.safe_load(yaml.safe_dump(spec))
    rebuilt = _build_model(plain, name, base.registry, base, None)
    assert type(rebuilt) is type(model)
    assert rebuilt.spec() == spec
    state, again = model.state_dict(), rebuilt.state_dict()
    assert list(again) == list(state)
    for key, value in state.items():
        assert again[key].dtype == value.dtype and torch.equal(again[key], value), key
    args = inputs(name, model, (3,))
    torch.testing.assert_close(rebuilt(*args), model(*args), **EXACT)
    for a, b in zip(rebuilt.jacobian(*args), model.jacobian(*args)):
        torch.testing.assert_close(a, b, **EXACT)


@pytest.mark.parametrize("name", NAMES)
def test_float32_values_and_jacobians_are_finite_and_close(name):
    model64 = EXAMPLES[name].build()
    with default_dtype(torch.float32):
        model32 = EXAMPLES[name].build()
    args64 = inputs(name, model64, (3,))
    args32 = tuple(a.float() if isinstance(a, torch.Tensor) else a for a in args64)
    for out32, out64 in zip(model32.jacobian(*args32), model64.jacobian(*args64)):
        assert out32.dtype == torch.float32
        assert torch.isfinite(out32).all()
        scale = out64.abs().max().clamp_min(1.0)
        torch.testing.assert_close(out32.double(), out64, rtol=1e-4, atol=1e-4 * scale.item())


def filter_around(name: str, model) -> tuple[ExtendedKalmanFilter, str]:
    """A filter with the example's model and its partner; the model's owner prefix."""
    partner = EXAMPLES[name].partner(model.state_space)
    motion, sensor = (model, partner) if is_motion(model) else (partner, model)
    q = DiagonalCovariance([0.01] * motion.state_space.tangent_dim)
    r = DiagonalCovariance([0.1] * sensor.measurement_dim)
    ekf = ExtendedKalmanFilter(motion, q, {"sensor": sensor}, {"sensor": r})
    return ekf, "motion" if is_motion(model) else "sensor"


@pytest.mark.parametrize("name", NAMES)
def test_calibration_exports_and_reloads(name, tmp_path):
    example = EXAMPLES[name]
    model = example.build()
    if example.partner is None:
        assert not model.calibration(), "a model with calibration needs a partner"
        pytest.skip(example.no_partner)
    initial = {c.name: c.value.detach().clone() for c in model.calibration()}
    perturb_parameters(model)
    for calib in model.calibration():
        assert (calib.value != initial[calib.name]).all(), f"{calib.name} did not move"
    ekf, owner = filter_around(name, model)
    learned = parameter_values(ekf, learnable_only=True)
    for prefix, calib in named_calibration(ekf):
        if calib.learnable:
            for key, value in calib.entries():
                assert learned[f"{prefix}.{key}"] == value, f"{prefix}.{key}"
    assert {f"{owner}.{c.name}" for c in model.calibration()} <= set(calibration_by_key(ekf))

    gen = torch.Generator().manual_seed(4)
    controls = example.control() + 0.05 * torch.randn(
        2, 4, example.control().shape[0], generator=gen
    )
    x0 = example.state().expand(2, -1)
    d = ekf.tangent_dim
    data = simulate(ekf, controls, x0, torch.full((d,), 0.01), example.dt, generator=gen)
    result = run(ekf, data)
    assert torch.isfinite(result.log_likelihood).all() and result.count.sum() > 0

    yaml_path, st_path = export_params(ekf, tmp_path / "params.yaml", dt=example.dt)
    values = calibration_by_key(ekf)
    tensors = load_file(str(st_path))
    for key, value in values.items():
        assert torch.equal(tensors[f"calibration.{key}"], value), key

    exact, dt = load_params(yaml_path)
    assert dt == example.dt
    reloaded = calibration_by_key(exact)
    assert reloaded.keys() == values.keys()
    for key, value in values.items():
        assert torch.equal(reloaded[key], value), key
    again = run(exact, data)
    for field in ("mean", "cov", "log_likelihood", "nis"):
        assert torch.equal(getattr(again, field), getattr(result, field)), field

    st_path.unlink()
    from_yaml, _ = load_params(yaml_path)
    rebuilt = calibration_by_key(from_yaml)
    assert rebuilt.keys() == values.keys()
    for key, value in values.items():
        torch.testing.assert_close(rebuilt[key], value, rtol=1e-12, atol=1e-15, msg=key)
    yaml_run = run(from_yaml, data)
    torch.testing.assert_close(yaml_run.mean, result.mean, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(yaml_run.log_likelihood, result.log_likelihood, rtol=1e-9, atol=1e-9)
