"""Lie-group state spaces: rotations, poses and products of them as :class:`Manifold` s.

Every space keeps its points as flat vectors ``(*B, dim)`` (what the filter stores) and its
errors in the tangent space ``(*B, tangent_dim)`` (what the covariance describes). All of
them use **right** (body-frame) perturbations,

    retract(x, δ) = x · exp(δ),        local(x, y) = log(x⁻¹ · y),

so ``retract(x, local(x, y)) == y`` for every pair and ``local(x, retract(x, δ)) == δ``
while the rotation angle of δ is below π.

=================  =====  =======  ======================================================
space              dim    tangent  point layout
=================  =====  =======  ======================================================
SO3Space           9      3        R, row-major: (R00, R01, R02, R10, ..., R22)
QuaternionSpace    4      3        unit quaternion q = (w, x, y, z)
SE3Space           12     6        top 3×4 block [R | p] row-major (the KITTI pose-file
                                   layout): translation at ambient indices 3, 7, 11;
                                   tangent ξ = (v, ω) as in :mod:`torchekf.lie.se3`
ProductSpace       Σ      Σ        components concatenated in the given order
=================  =====  =======  ======================================================

The rotation tangent is the rotation vector φ of :mod:`torchekf.lie.so3`; QuaternionSpace
uses ``retract(q, φ) = q ∘ exp(φ/2)``, so the same φ moves a quaternion and its rotation
matrix to the same rotation. Its ``local`` picks the sign of ``q⁻¹ ∘ p`` with ``w ≥ 0``
(q and −q are one rotation), so the error is the shortest rotation vector and
``retract(q, local(q, p)) == ±p``.

Every map is batched over leading dims (x and δ broadcast), differentiable and safe under
``torch.func.vmap`` / ``jacfwd`` (the generic Jacobian path of the models). ``normalize``
re-projects a point that has drifted numerically off the group (long products in low
precision); the filter core does not call it by itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from torchekf.lie import quaternion, se3, so3
from torchekf.manifolds import Manifold, VectorSpace

__all__ = [
    "SO3Space",
    "QuaternionSpace",
    "SE3Space",
    "ProductSpace",
    "rotation_blocks",
    "space_from_spec",
]


def _check_last(name: str, t: Tensor, size: int, what: str) -> None:
    if t.shape[-1:] != (size,):
        raise ValueError(f"{name} must have shape (*B, {size}) ({what}), got {tuple(t.shape)}")


class _Singleton(Manifold):
    """Shared equality / hashing for parameter-free spaces."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self)

    def __hash__(self) -> int:
        return hash(type(self).__name__)


class SO3Space(_Singleton):
    """SO(3) with points stored as row-major rotation matrices (dim 9, tangent 3).

    ``retract(R, φ) = R exp(φ^)`` and ``local(R, S) = log(Rᵀ S)`` (right perturbation: φ
    is a rotation vector in the body frame of R).
    """

    dim = 9
    tangent_dim = 3

    @staticmethod
    def to_matrix(x: Tensor) -> Tensor:
        """Rotation matrices of points. Args: x ``(*B, 9)``. Returns ``(*B, 3, 3)``."""
        _check_last("x", x, 9, "row-major rotation matrices")
        return x.reshape(*x.shape[:-1], 3, 3)

    @staticmethod
    def from_matrix(R: Tensor) -> Tensor:
        """Points of rotation matrices. Args: R ``(*B, 3, 3)``. Returns ``(*B, 9)``."""
        if R.shape[-2:] != (3, 3):
            raise ValueError(f"R must have shape (*B, 3, 3), got {tuple(R.shape)}")
        return R.reshape(*R.shape[:-2], 9)

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        _check_last("delta", delta, 3, "rotation vectors")
        return self.from_matrix(self.to_matrix(x) @ so3.exp(delta))

    def local(self, x: Tensor, y: Tensor) -> Tensor:
        return so3.log(self.to_matrix(x).mT @ self.to_matrix(y))

    def normalize(self, x: Tensor) -> Tensor:
        """Re-orthonormalise a matrix that has drifted slightly off SO(3): its polar
        factor by Newton–Schulz steps (:func:`torchekf.lie.so3.orthonormalize`), smooth
        near SO(3), exact (up to rounding) on rotations.

        Args:
            x: ``(*B, 9)``, nearly orthonormal with det > 0.

        Returns:
            ``(*B, 9)``.
        """
        return self.from_matrix(so3.orthonormalize(self.to_matrix(x)))

    def spec(self) -> dict:
        return {"type": "so3", "layout": "rotation_matrix_row_major", "perturbation": "right"}


class QuaternionSpace(_Singleton):
    """Unit quaternions in wxyz order (dim 4, tangent 3: a body-frame rotation vector).

    ``retract(q, φ) = q ∘ exp(φ/2)`` and ``local(q, p) = 2 log(±q⁻¹ ∘ p)`` with the sign
    that makes the scalar part ≥ 0, so ``to_rotation_matrix(retract(q, φ)) =
    R(q) exp(φ^)`` — the same as :class:`SO3Space`.
    """

    dim = 4
    tangent_dim = 3

    @staticmethod
    def to_matrix(x: Tensor) -> Tensor:
        """Rotation matrices. Args: x ``(*B, 4)`` (wxyz). Returns ``(*B, 3, 3)``."""
        _check_last("x", x, 4, "wxyz quaternions")
        return quaternion.to_rotation_matrix(x)

    @staticmethod
    def from_matrix(R: Tensor) -> Tensor:
        """Unit quaternions (w ≥ 0). Args: R ``(*B, 3, 3)``. Returns ``(*B, 4)``."""
        if R.shape[-2:] != (3, 3):
            raise ValueError(f"R must have shape (*B, 3, 3), got {tuple(R.shape)}")
        return quaternion.from_rotation_matrix(R)

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        _check_last("x", x, 4, "wxyz quaternions")
        _check_last("delta", delta, 3, "rotation vectors")
        return quaternion.multiply(x, quaternion.exp(0.5 * delta))

    def local(self, x: Tensor, y: Tensor) -> Tensor:
        _check_last("x", x, 4, "wxyz quaternions")
        _check_last("y", y, 4, "wxyz quaternions")
        # conj instead of inverse: log's direction and angle do not depend on the norm
        r = quaternion.multiply(quaternion.conjugate(x), y)
        r = torch.where(r[..., :1] < 0, -r, r)
        return 2.0 * quaternion.log(r)

    def normalize(self, x: Tensor) -> Tensor:
        """``q / |q|`` (the sign is kept). Args: x ``(*B, 4)``. Returns ``(*B, 4)``."""
        _check_last("x", x, 4, "wxyz quaternions")
        return quaternion.normalize(x)

    def spec(self) -> dict:
        return {"type": "quaternion", "order": "wxyz", "perturbation": "right"}


class SE3Space(_Singleton):
    """SE(3) with points stored as the top 3×4 block ``[R | p]`` row-major (dim 12).

    Tangent ξ = (v, ω) (translation first, :mod:`torchekf.lie.se3`);
    ``retract(T, ξ) = T exp(ξ^)`` and ``local(T, S) = log(T⁻¹ S)`` (right perturbation:
    ξ is expressed in the body frame of T). The translation p sits at ambient indices
    (3, 7, 11), see :attr:`translation_indices`.
    """

    dim = 12
    tangent_dim = 6
    translation_indices = (3, 7, 11)

    @staticmethod
    def to_matrix(x: Tensor) -> Tensor:
        """Homogeneous transforms. Args: x ``(*B, 12)``. Returns ``(*B, 4, 4)``."""
        _check_last("x", x, 12, "[R | p] row-major")
        top = x.reshape(*x.shape[:-1], 3, 4)
        return se3.from_rotation_translation(top[..., :3], top[..., 3])

    @staticmethod
    def from_matrix(T: Tensor) -> Tensor:
        """Points of transforms. Args: T ``(*B, 4, 4)`` or ``(*B, 3, 4)``. Returns ``(*B, 12)``."""
        if T.shape[-2:] not in ((4, 4), (3, 4)):
            raise ValueError(f"T must have shape (*B, 4, 4) or (*B, 3, 4), got {tuple(T.shape)}")
        return T[..., :3, :].reshape(*T.shape[:-2], 12)

    @staticmethod
    def from_rotation_translation(R: Tensor, p: Tensor) -> Tensor:
        """Points from ``R (*B, 3, 3)`` and ``p (*B, 3)`` (broadcast). Returns ``(*B, 12)``."""
        return SE3Space.from_matrix(se3.from_rotation_translation(R, p))

    @staticmethod
    def rotation(x: Tensor) -> Tensor:
        """R. Args: x ``(*B, 12)``. Returns ``(*B, 3, 3)``."""
        _check_last("x", x, 12, "[R | p] row-major")
        return x.reshape(*x.shape[:-1], 3, 4)[..., :3]

    @staticmethod
    def translation(x: Tensor) -> Tensor:
        """p. Args: x ``(*B, 12)``. Returns ``(*B, 3)``."""
        _check_last("x", x, 12, "[R | p] row-major")
        return x.reshape(*x.shape[:-1], 3, 4)[..., 3]

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        _check_last("x", x, 12, "[R | p] row-major")
        _check_last("delta", delta, 6, "twists (v, w)")
        top = x.reshape(*x.shape[:-1], 3, 4) @ se3.exp(delta)  # [R | p] T_δ = top of T T_δ
        return top.reshape(*top.shape[:-2], 12)

    def local(self, x: Tensor, y: Tensor) -> Tensor:
        return se3.log(se3.inverse(self.to_matrix(x)) @ self.to_matrix(y))

    def normalize(self, x: Tensor) -> Tensor:
        """Re-orthonormalise R (as :meth:`SO3Space.normalize`); p is kept."""
        R = so3.orthonormalize(self.rotation(x))
        return self.from_rotation_translation(R, self.translation(x))

    def spec(self) -> dict:
        return {
            "type": "se3",
            "layout": "top_3x4_row_major",
            "tangent": "v,w",
            "perturbation": "right",
        }


class ProductSpace(Manifold):
    """A Cartesian product of named spaces, e.g. an IMU state::

        ProductSpace([("p", VectorSpace(3)), ("R", SO3Space()), ("v", VectorSpace(3)),
                      ("b_g", VectorSpace(3)), ("b_a", VectorSpace(3))])

    Points and tangent vectors are the components concatenated in this order;
    ``retract`` and ``local`` act componentwise (so a (p, R) product is SO(3) × ℝ³, not
    SE(3): its position error is in the world frame, not the body frame).

    Args:
        components: ``(name, space)`` pairs (or a mapping name → space, in its order);
            names must be unique non-empty strings.
    """

    def __init__(self, components: Sequence[tuple[str, Manifold]] | Mapping[str, Manifold]):
        items = list(components.items()) if isinstance(components, Mapping) else list(components)
        if not items:
            raise ValueError("ProductSpace needs at least one (name, space) component")
        names = []
        for item in items:
            if not (isinstance(item, (tuple, list)) and len(item) == 2):
                raise ValueError(f"components must be (name, space) pairs, got {item!r}")
            name, space = item
            if not isinstance(name, str) or not name:
                raise ValueError(f"component names must be non-empty strings, got {name!r}")
            if not isinstance(space, Manifold):
                raise ValueError(
                    f"component {name!r} must be a Manifold, got {type(space).__name__}"
                )
            names.append(name)
        if len(set(names)) != len(names):
            raise ValueError(f"component names must be unique, got {names}")
        self.components: tuple[tuple[str, Manifold], ...] = tuple((n, s) for n, s in items)
        self._ambient: dict[str, slice] = {}
        self._tangent: dict[str, slice] = {}
        a = t = 0
        for name, space in self.components:
            self._ambient[name] = slice(a, a + space.dim)
            self._tangent[name] = slice(t, t + space.tangent_dim)
            a += space.dim
            t += space.tangent_dim
        self.dim = a
        self.tangent_dim = t

    @property
    def names(self) -> tuple[str, ...]:
        """Component names in order."""
        return tuple(n for n, _ in self.components)

    @property
    def tangent_names(self) -> tuple[str, ...]:
        """One label per tangent coordinate: ``name`` or ``name_i``."""
        out: list[str] = []
        for name, space in self.components:
            if space.tangent_dim == 1:
                out.append(name)
            else:
                out.extend(f"{name}_{i}" for i in range(space.tangent_dim))
        return tuple(out)

    def __getitem__(self, name: str) -> Manifold:
        return dict(self.components)[self._known(name)]

    def _known(self, name: str) -> str:
        if name not in self._ambient:
            raise KeyError(f"no component {name!r}; the components are {list(self.names)}")
        return name

    def slices(self, name: str) -> tuple[slice, slice]:
        """``(ambient slice, tangent slice)`` of a component.

        ``x[..., a]`` is the component's point and ``P[..., t, t]`` its covariance block.
        """
        name = self._known(name)
        return self._ambient[name], self._tangent[name]

    def ambient_slice(self, name: str) -> slice:
        """Slice of the component in a point ``(*B, dim)``."""
        return self.slices(name)[0]

    def tangent_slice(self, name: str) -> slice:
        """Slice of the component in a tangent vector ``(*B, tangent_dim)``."""
        return self.slices(name)[1]

    def split(self, x: Tensor) -> dict[str, Tensor]:
        """Components of points. Args: x ``(*B, dim)``. Returns name → ``(*B, dim_i)``."""
        _check_last("x", x, self.dim, "a product-space point")
        return {name: x[..., self._ambient[name]] for name in self.names}

    def join(self, parts: Mapping[str, Tensor]) -> Tensor:
        """Concatenate components (batch shapes broadcast) into points ``(*B, dim)``.

        Args:
            parts: name → ``(*B, dim_i)`` for every component.
        """
        missing, extra = set(self.names) - set(parts), set(parts) - set(self.names)
        if missing or extra:
            raise ValueError(
                f"join needs exactly the components {list(self.names)}; "
                f"missing {sorted(missing)}, unknown {sorted(extra)}"
            )
        pieces = []
        for name, space in self.components:
            _check_last(f"parts[{name!r}]", parts[name], space.dim, "the component's points")
            pieces.append(parts[name])
        batch = torch.broadcast_shapes(*(p.shape[:-1] for p in pieces))
        return torch.cat([p.expand(*batch, p.shape[-1]) for p in pieces], dim=-1)

    def retract(self, x: Tensor, delta: Tensor) -> Tensor:
        _check_last("x", x, self.dim, "a product-space point")
        _check_last("delta", delta, self.tangent_dim, "a product-space tangent vector")
        return torch.cat(
            [
                space.retract(x[..., self._ambient[n]], delta[..., self._tangent[n]])
                for n, space in self.components
            ],
            dim=-1,
        )

    def local(self, x: Tensor, y: Tensor) -> Tensor:
        _check_last("x", x, self.dim, "a product-space point")
        _check_last("y", y, self.dim, "a product-space point")
        return torch.cat(
            [
                space.local(x[..., self._ambient[n]], y[..., self._ambient[n]])
                for n, space in self.components
            ],
            dim=-1,
        )

    def normalize(self, x: Tensor) -> Tensor:
        """Apply each component's ``normalize`` (components without one are kept)."""
        _check_last("x", x, self.dim, "a product-space point")
        pieces = []
        for name, space in self.components:
            part = x[..., self._ambient[name]]
            fn = getattr(space, "normalize", None)
            pieces.append(fn(part) if fn is not None else part)
        return torch.cat(pieces, dim=-1)

    def spec(self) -> dict:
        return {
            "type": "product",
            "components": [{"name": n, "space": s.spec()} for n, s in self.components],
        }

    def __repr__(self) -> str:
        inner = ", ".join(f"({n!r}, {s!r})" for n, s in self.components)
        return f"ProductSpace([{inner}])"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ProductSpace) and other.components == self.components

    def __hash__(self) -> int:
        return hash(("product", self.components))


def rotation_blocks(space: Manifold, x: Tensor) -> list[Tensor]:
    """The rotation matrices that points of ``space`` store: one per :class:`SO3Space`
    or :class:`SE3Space` component (its R), in the components' order, through nested
    products; none for other spaces (quaternions are rotations whatever their sign).

    Args:
        space: the space.
        x: points ``(*B, space.dim)``.

    Returns:
        A list of ``(*B, 3, 3)`` matrices.
    """
    if isinstance(space, SO3Space):
        return [SO3Space.to_matrix(x)]
    if isinstance(space, SE3Space):
        return [SE3Space.rotation(x)]
    if isinstance(space, ProductSpace):
        return [
            block
            for name, component in space.components
            for block in rotation_blocks(component, x[..., space.ambient_slice(name)])
        ]
    return []


_SINGLETONS: dict[str, type[Manifold]] = {
    "so3": SO3Space,
    "quaternion": QuaternionSpace,
    "se3": SE3Space,
}


def space_from_spec(spec: Mapping) -> Manifold:
    """Rebuild a space from its :meth:`~Manifold.spec` (vector, so3, quaternion, se3, product).

    Args:
        spec: a mapping with a ``type`` key, as returned by ``spec()``.

    Returns:
        The space (equal to the one that produced ``spec``).
    """
    if not isinstance(spec, Mapping) or "type" not in spec:
        raise ValueError(f"a space spec must be a mapping with a 'type' key, got {spec!r}")
    kind = spec["type"]
    if kind == "vector":
        return VectorSpace(spec["dim"], spec.get("angle_indices", ()))
    if kind in _SINGLETONS:
        space = _SINGLETONS[kind]()
        if dict(spec) != space.spec():
            raise ValueError(f"unsupported {kind} space spec {dict(spec)}; expected {space.spec()}")
        return space
    if kind == "product":
        return ProductSpace([(c["name"], space_from_spec(c["space"])) for c in spec["components"]])
    raise ValueError(
        f"unknown space type {kind!r}; known: vector, {', '.join(_SINGLETONS)}, product"
    )
