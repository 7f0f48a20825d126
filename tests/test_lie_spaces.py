"""Lie-group state spaces: retract/local inverse pairs, layouts, quaternion ↔ matrix
agreement, product slices, Jacobians under torch.func, finiteness at 0 and near π."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import central_difference
from torch.func import jacfwd, vmap

from torchekf.lie import se3, so3
from torchekf.lie_spaces import (
    ProductSpace,
    QuaternionSpace,
    SE3Space,
    SO3Space,
    rotation_blocks,
    space_from_spec,
)
from torchekf.manifolds import VectorSpace
from torchekf.models.base import FunctionMotionModel

BATCH_SHAPES = [(), (1,), (3, 2)]
TOL = dict(atol=1e-10, rtol=0.0)
MAX_ANGLE = 3.0  # rotation angle of random tangent vectors: below π, so log(exp(δ)) = δ


def imu_space() -> ProductSpace:
    return ProductSpace(
        [
            ("p", VectorSpace(3)),
            ("R", SO3Space()),
            ("v", VectorSpace(3)),
            ("b_g", VectorSpace(3)),
            ("yaw", VectorSpace(1, angle_indices=(0,))),
        ]
    )


def nested_space() -> ProductSpace:
    return ProductSpace([("T", SE3Space()), ("q", QuaternionSpace()), ("imu", imu_space())])


SPACES = {
    "so3": SO3Space,
    "quaternion": QuaternionSpace,
    "se3": SE3Space,
    "product": imu_space,
    "nested": nested_space,
}


def rotation_vectors(batch, gen, max_angle=MAX_ANGLE) -> torch.Tensor:
    axis = torch.randn(*batch, 3, generator=gen)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return axis * (max_angle * torch.rand(*batch, 1, generator=gen))


def random_tangent(space, batch, gen) -> torch.Tensor:
    """Tangent vectors whose rotation parts have angles below MAX_ANGLE (< π)."""
    if isinstance(space, (SO3Space, QuaternionSpace)):
        return rotation_vectors(batch, gen)
    if isinstance(space, SE3Space):
        return torch.cat(
            [2 * torch.randn(*batch, 3, generator=gen), rotation_vectors(batch, gen)], -1
        )
    if isinstance(space, VectorSpace):
        delta = torch.randn(*batch, space.dim, generator=gen)
        if space.angle_indices:  # keep wrapped components inside (−π, π)
            delta[..., list(space.angle_indices)] = (
                torch.rand(*batch, len(space.angle_indices), generator=gen) * 6.0 - 3.0
            )
        return delta
    return torch.cat([random_tangent(s, batch, gen) for _, s in space.components], -1)


def identity(space, batch) -> torch.Tensor:
    if isinstance(space, SO3Space):
        x = SO3Space.from_matrix(torch.eye(3))
    elif isinstance(space, QuaternionSpace):
        x = torch.tensor([1.0, 0.0, 0.0, 0.0])
    elif isinstance(space, SE3Space):
        x = SE3Space.from_matrix(torch.eye(4))
    elif isinstance(space, VectorSpace):
        x = torch.zeros(space.dim)
    else:
        return torch.cat([identity(s, batch) for _, s in space.components], -1)
    return x.expand(*batch, space.dim).clone()


def random_point(space, batch, gen) -> torch.Tensor:
    return space.retract(identity(space, batch), random_tangent(space, batch, gen))


def same_point(space, a: torch.Tensor, b: torch.Tensor) -> None:
    """Equal points; quaternion components may differ by sign (same rotation)."""
    if isinstance(space, QuaternionSpace):
        flip = (a * b).sum(-1, keepdim=True) < 0
        a = torch.where(flip, -a, a)
    if isinstance(space, ProductSpace):
        for name, sub in space.components:
            sl = space.ambient_slice(name)
            same_point(sub, a[..., sl], b[..., sl])
        return
    torch.testing.assert_close(a, b, **TOL)


# ---------------------------------------------------------------- inverse pairs


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("name", SPACES)
def test_retract_of_local_is_the_point(name, batch):
    space = SPACES[name]()
    gen = torch.Generator().manual_seed(1)
    x, y = random_point(space, batch, gen), random_point(space, batch, gen)
    delta = space.local(x, y)
    assert delta.shape == (*batch, space.tangent_dim)
    out = space.retract(x, delta)
    assert out.shape == (*batch, space.dim)
    same_point(space, out, y)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("name", SPACES)
def test_local_of_retract_is_the_tangent(name, batch):
    space = SPACES[name]()
    gen = torch.Generator().manual_seed(2)
    x = random_point(space, batch, gen)
    delta = random_tangent(space, batch, gen)
    torch.testing.assert_close(space.local(x, space.retract(x, delta)), delta, **TOL)
    torch.testing.assert_close(space.local(x, x), torch.zeros_like(delta), **TOL)


@pytest.mark.parametrize("name", SPACES)
def test_x_and_delta_broadcast(name):
    space = SPACES[name]()
    gen = torch.Generator().manual_seed(3)
    x = random_point(space, (), gen)
    delta = random_tangent(space, (4,), gen)
    out = space.retract(x, delta)
    assert out.shape == (4, space.dim)
    torch.testing.assert_close(space.local(x, out), delta, **TOL)


def test_quaternion_local_picks_the_short_way_for_either_sign():
    space = QuaternionSpace()
    gen = torch.Generator().manual_seed(4)
    q = random_point(space, (5,), gen)
    delta = random_tangent(space, (5,), gen)
    p = space.retract(q, delta)
    torch.testing.assert_close(space.local(q, -p), delta, **TOL)
    torch.testing.assert_close(space.local(-q, p), delta, **TOL)


def test_quaternion_local_ignores_the_norm():
    """A slightly non-unit quaternion (drift) gives the same error as its normalised one."""
    space = QuaternionSpace()
    gen = torch.Generator().manual_seed(5)
    q, p = random_point(space, (4,), gen), random_point(space, (4,), gen)
    torch.testing.assert_close(space.local(1.001 * q, 0.998 * p), space.local(q, p), **TOL)


# ---------------------------------------------------------------- quaternion ↔ matrix


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_quaternion_and_matrix_retractions_agree(batch):
    qs, rs = QuaternionSpace(), SO3Space()
    gen = torch.Generator().manual_seed(6)
    q = random_point(qs, batch, gen)
    R = SO3Space.from_matrix(QuaternionSpace.to_matrix(q))
    delta = random_tangent(qs, batch, gen)
    torch.testing.assert_close(
        QuaternionSpace.to_matrix(qs.retract(q, delta)),
        SO3Space.to_matrix(rs.retract(R, delta)),
        **TOL,
    )
    p = random_point(qs, batch, gen)
    S = SO3Space.from_matrix(QuaternionSpace.to_matrix(p))
    torch.testing.assert_close(qs.local(q, p), rs.local(R, S), **TOL)


def test_quaternion_from_to_matrix_round_trip():
    gen = torch.Generator().manual_seed(7)
    q = random_point(QuaternionSpace(), (6,), gen)
    back = QuaternionSpace.from_matrix(QuaternionSpace.to_matrix(q))
    same_point(QuaternionSpace(), back, q)


# ---------------------------------------------------------------- layouts


def test_so3_layout_is_row_major():
    R = so3.exp(torch.tensor([0.3, -0.5, 0.9]))
    x = SO3Space.from_matrix(R)
    assert x[1].item() == R[0, 1].item() and x[3].item() == R[1, 0].item()
    torch.testing.assert_close(SO3Space.to_matrix(x), R, **TOL)
    delta = torch.tensor([0.1, 0.2, -0.3])
    torch.testing.assert_close(
        SO3Space.to_matrix(SO3Space().retract(x, delta)), R @ so3.exp(delta), **TOL
    )


def test_se3_layout_is_the_top_3x4_block():
    T = se3.exp(torch.tensor([1.0, -2.0, 0.5, 0.3, -0.5, 0.9]))
    x = SE3Space.from_matrix(T)
    assert x.shape == (12,)
    torch.testing.assert_close(x.reshape(3, 4), T[:3], **TOL)
    torch.testing.assert_close(x[list(SE3Space.translation_indices)], T[:3, 3], **TOL)
    torch.testing.assert_close(SE3Space.to_matrix(x), T, **TOL)
    torch.testing.assert_close(SE3Space.rotation(x), T[:3, :3], **TOL)
    torch.testing.assert_close(SE3Space.translation(x), T[:3, 3], **TOL)
    torch.testing.assert_close(SE3Space.from_rotation_translation(T[:3, :3], T[:3, 3]), x, **TOL)
    torch.testing.assert_close(SE3Space.from_matrix(T[:3]), x, **TOL)


def test_se3_right_perturbation():
    """retract(T, ξ) = T exp(ξ^) (body frame) and local(T, S) = log(T⁻¹ S), ξ = (v, ω)."""
    gen = torch.Generator().manual_seed(8)
    space = SE3Space()
    x, y = random_point(space, (3,), gen), random_point(space, (3,), gen)
    xi = random_tangent(space, (3,), gen)
    T = SE3Space.to_matrix(x)
    torch.testing.assert_close(SE3Space.to_matrix(space.retract(x, xi)), T @ se3.exp(xi), **TOL)
    torch.testing.assert_close(
        space.local(x, y), se3.log(se3.inverse(T) @ SE3Space.to_matrix(y)), **TOL
    )
    # a pure translation step moves the origin along the body axes: p + R v
    v = torch.tensor([1.0, 2.0, 3.0])
    moved = space.retract(x, torch.cat([v, torch.zeros(3)]).expand(3, 6))
    torch.testing.assert_close(
        SE3Space.translation(moved), SE3Space.translation(x) + so3.act(T[..., :3, :3], v), **TOL
    )


# ---------------------------------------------------------------- product space


def test_product_dimensions_slices_split_join():
    space = imu_space()
    assert (space.dim, space.tangent_dim) == (19, 13)
    assert space.names == ("p", "R", "v", "b_g", "yaw")
    assert space.slices("R") == (slice(3, 12), slice(3, 6))
    assert space.slices("v") == (slice(12, 15), slice(6, 9))
    assert space.ambient_slice("yaw") == slice(18, 19)
    assert space.tangent_slice("yaw") == slice(12, 13)
    assert space["R"] == SO3Space()
    assert space.tangent_names[:4] == ("p_0", "p_1", "p_2", "R_0")
    assert space.tangent_names[-1] == "yaw"
    assert len(space.tangent_names) == space.tangent_dim
    gen = torch.Generator().manual_seed(9)
    x = random_point(space, (2, 3), gen)
    parts = space.split(x)
    assert parts["R"].shape == (2, 3, 9)
    torch.testing.assert_close(space.join(parts), x, rtol=0, atol=0)
    # join broadcasts batch shapes
    parts["b_g"] = torch.zeros(3)
    assert space.join(parts).shape == (2, 3, 19)
    with pytest.raises(KeyError, match="no component 'q'"):
        space.slices("q")
    with pytest.raises(ValueError, match="missing"):
        space.join({"p": torch.zeros(3)})


def test_product_acts_componentwise():
    space = nested_space()
    gen = torch.Generator().manual_seed(10)
    x, y = random_point(space, (4,), gen), random_point(space, (4,), gen)
    delta = random_tangent(space, (4,), gen)
    out, err = space.retract(x, delta), space.local(x, y)
    for name, sub in space.components:
        a, t = space.slices(name)
        torch.testing.assert_close(out[..., a], sub.retract(x[..., a], delta[..., t]), **TOL)
        torch.testing.assert_close(err[..., t], sub.local(x[..., a], y[..., a]), **TOL)


def test_product_rejects_bad_components():
    with pytest.raises(ValueError, match="at least one"):
        ProductSpace([])
    with pytest.raises(ValueError, match="unique"):
        ProductSpace([("a", VectorSpace(1)), ("a", SO3Space())])
    with pytest.raises(ValueError, match="must be a Manifold"):
        ProductSpace([("a", 3)])
    with pytest.raises(ValueError, match="non-empty strings"):
        ProductSpace([("", SO3Space())])
    with pytest.raises(ValueError, match="pairs"):
        ProductSpace([SO3Space()])
    assert ProductSpace({"a": SO3Space(), "b": VectorSpace(2)}).dim == 11


# ---------------------------------------------------------------- identity, spec, errors


def test_equality_hash_repr():
    assert SO3Space() == SO3Space() and hash(SO3Space()) == hash(SO3Space())
    assert SO3Space() != QuaternionSpace() and SE3Space() != VectorSpace(12)
    assert len({SO3Space(), SO3Space(), SE3Space(), QuaternionSpace()}) == 3
    assert imu_space() == imu_space() and hash(imu_space()) == hash(imu_space())
    other = ProductSpace([("p", VectorSpace(3)), ("R", SO3Space())])
    assert other != imu_space()
    assert ProductSpace([("R", SO3Space()), ("p", VectorSpace(3))]) != other  # order matters
    assert repr(SE3Space()) == "SE3Space()"
    expected = "ProductSpace([('p', VectorSpace(dim=3, angle_indices=())), ('R', SO3Space())])"
    assert repr(other) == expected


@pytest.mark.parametrize("name", SPACES)
def test_spec_round_trip(name):
    space = SPACES[name]()
    spec = space.spec()
    assert isinstance(spec["type"], str)
    assert space_from_spec(spec) == space


def test_space_from_spec_errors():
    with pytest.raises(ValueError, match="unknown space type"):
        space_from_spec({"type": "so2"})
    with pytest.raises(ValueError, match="'type' key"):
        space_from_spec({"dim": 3})
    with pytest.raises(ValueError, match="unsupported se3"):
        space_from_spec({"type": "se3", "layout": "matrix_4x4"})


def test_wrong_sizes_raise():
    with pytest.raises(ValueError, match=r"delta must have shape \(\*B, 3\)"):
        SO3Space().retract(torch.zeros(9), torch.zeros(4))
    with pytest.raises(ValueError, match=r"x must have shape \(\*B, 9\)"):
        SO3Space().local(torch.zeros(16), torch.zeros(16))
    with pytest.raises(ValueError, match=r"x must have shape \(\*B, 12\)"):
        SE3Space().retract(torch.zeros(16), torch.zeros(6))
    with pytest.raises(ValueError, match=r"delta must have shape \(\*B, 3\)"):
        QuaternionSpace().retract(torch.tensor([1.0, 0, 0, 0]), torch.zeros(4))
    with pytest.raises(ValueError, match=r"delta must have shape \(\*B, 13\)"):
        imu_space().retract(torch.zeros(19), torch.zeros(12))


# ---------------------------------------------------------------- normalize


def test_normalize_removes_drift_and_keeps_rotations():
    gen = torch.Generator().manual_seed(11)
    for space in (SO3Space(), SE3Space(), QuaternionSpace(), imu_space()):
        x = random_point(space, (5,), gen)
        torch.testing.assert_close(space.normalize(x), x, atol=1e-14, rtol=0)
    x = random_point(SO3Space(), (5,), gen)
    drifted = x + 1e-6 * torch.randn(5, 9, generator=gen)
    R = SO3Space.to_matrix(SO3Space().normalize(drifted))
    torch.testing.assert_close(R @ R.mT, torch.eye(3).expand(5, 3, 3), atol=1e-14, rtol=0)
    assert (torch.linalg.det(R) > 0).all()
    torch.testing.assert_close(SO3Space.from_matrix(R), x, atol=1e-5, rtol=0)
    q = torch.tensor([2.0, 0.0, 0.0, 0.0])
    torch.testing.assert_close(QuaternionSpace().normalize(q), torch.tensor([1.0, 0, 0, 0]))


# ---------------------------------------------------------------- Jacobians, finiteness


@pytest.mark.parametrize("name", SPACES)
def test_tangent_jacobians_under_vmap_jacfwd(name):
    """∂ local(x, x ⊕ δ)/∂δ = I at δ = 0 and ∂ local(y, x ⊕ δ)/∂δ matches central differences."""
    space = SPACES[name]()
    gen = torch.Generator().manual_seed(12)
    x = random_point(space, (3,), gen)
    zero = torch.zeros(3, space.tangent_dim)
    jac = vmap(jacfwd(lambda x1, d: space.local(x1, space.retract(x1, d)), argnums=1))(x, zero)
    eye = torch.eye(space.tangent_dim).expand(3, -1, -1)
    torch.testing.assert_close(jac, eye, **TOL)
    # at y = x ⊕ δ0 (rotation parts well below π) compare with finite differences
    y = space.retract(x, 0.5 * random_tangent(space, (3,), gen))

    def err(x1, y1, d):
        return space.local(y1, space.retract(x1, d))

    jac = vmap(jacfwd(err, argnums=2))(x, y, zero)
    fd = central_difference(lambda d: err(x, y, d), zero, 1e-6)  # batched over the rows
    torch.testing.assert_close(jac, fd, atol=1e-7, rtol=0)


def test_generic_motion_jacobian_on_a_product_space():
    """A constant-velocity rigid body (p, R, v, ω) through FunctionMotionModel's autodiff path."""
    space = ProductSpace(
        [("p", VectorSpace(3)), ("R", SO3Space()), ("v", VectorSpace(3)), ("w", VectorSpace(3))]
    )

    def step(x, u, dt):
        parts = space.split(x)
        R = SO3Space.to_matrix(parts["R"])
        p = parts["p"] + dt * so3.act(R, parts["v"])
        R_next = SO3Space.from_matrix(R @ so3.exp(dt * parts["w"]))
        return space.join({"p": p, "R": R_next, "v": parts["v"] + dt * u, "w": parts["w"]})

    model = FunctionMotionModel(step, space.dim, 3, space)
    gen = torch.Generator().manual_seed(13)
    x = random_point(space, (4,), gen)
    u = torch.randn(4, 3, generator=gen)
    nxt, jac = model.jacobian(x, u, 0.1)
    assert nxt.shape == (4, 18) and jac.shape == (4, 12, 12)
    for b in range(4):
        y0 = step(x[b], u[b], 0.1)
        fd = central_difference(
            lambda d, b=b, y0=y0: space.local(y0, step(space.retract(x[b], d), u[b], 0.1)),
            torch.zeros(12),
            1e-6,
        )
        torch.testing.assert_close(jac[b], fd, atol=1e-7, rtol=0)


@pytest.mark.parametrize("name", ["so3", "quaternion", "se3"])
@pytest.mark.parametrize("angle", [0.0, 1e-9, math.pi - 1e-4])
def test_finite_values_and_gradients_at_zero_and_near_pi(name, angle):
    space = SPACES[name]()
    gen = torch.Generator().manual_seed(14)
    x = random_point(space, (2,), gen)
    axis = torch.tensor([[1.0, 2.0, -0.5], [0.0, 0.0, 1.0]])
    phi = angle * axis / axis.norm(dim=-1, keepdim=True)
    delta = phi if space.tangent_dim == 3 else torch.cat([torch.ones(2, 3), phi], -1)
    delta.requires_grad_(True)
    y = space.retract(x, delta)
    err = space.local(x, y)
    (grad,) = torch.autograd.grad(err.sum() + y.sum(), delta)
    assert torch.isfinite(err).all() and torch.isfinite(grad).all()
    torch.testing.assert_close(err, delta.detach(), atol=1e-8, rtol=0)


def test_rotation_blocks_are_the_rotations_a_point_stores():
    """SE(3)'s R and SO(3)'s matrix, through nested products in component order; none
    for vectors and quaternions."""
    gen = torch.Generator().manual_seed(13)
    space = nested_space()
    x = random_point(space, (4,), gen)
    blocks = rotation_blocks(space, x)
    pose, imu = x[..., space.ambient_slice("T")], x[..., space.ambient_slice("imu")]
    inner = imu_space()
    expected = [SE3Space.rotation(pose), SO3Space.to_matrix(imu[..., inner.ambient_slice("R")])]
    assert len(blocks) == 2
    for got, want in zip(blocks, expected):
        assert torch.equal(got, want)
        torch.testing.assert_close(got @ got.mT, torch.eye(3).expand(4, 3, 3), atol=1e-14, rtol=0)
    assert rotation_blocks(QuaternionSpace(), x[..., space.ambient_slice("q")]) == []
    assert rotation_blocks(VectorSpace(3), torch.zeros(4, 3)) == []
