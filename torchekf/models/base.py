"""Base classes of motion and observation models: the model contract.

A model is an ``nn.Module`` whose ``forward`` is batched over leading dimensions.
Jacobians are taken in the tangent space of the state, *per sample*:

* motion:      F = ∂ local(f(x, u), f(x ⊕ δ, u)) / ∂δ  at δ = 0,  shape ``(*B, d, d)``
* observation: H = ∂ local_z(h(x), h(x ⊕ δ)) / ∂δ      at δ = 0,  shape ``(*B, K, m, d)``

Built-in models override :meth:`MotionModel.jacobian` / :meth:`ObservationModel.jacobian`
with analytic expressions; a user model may implement ``forward`` only and gets the
generic path, ``torch.func.vmap(torch.func.jacfwd(...))`` over a single-sample function
(never a Jacobian across the batch). Both keep the Jacobian in the autograd graph, so
gradients of a loss reach every parameter through F and H.

Everything the rest of the library asks of a model is declared here:

* ``state_space`` (and ``measurement_space``), ``tangent_names`` /
  ``measurement_names`` (labels in reports);
* :meth:`Model.calibration` — the model's named values (noise aside) with units and
  whether each is learned: the report, the export and the reload loop over it;
* :meth:`Model.spec` — a plain-data description that rebuilds the model: its
  constructor arguments, recorded when it was built, with the current (learned) values
  of its calibration in place. A user model gets it without writing anything, as long
  as its constructor arguments are plain data (numbers, strings, lists, tensors, spaces
  or modules that have a ``spec()``);
* a registry of the built-in models by class name (:data:`MotionModel.registry`,
  :data:`ObservationModel.registry`), which configs and the test suite use.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import Tensor, nn
from torch.func import jacfwd, vmap

from torchekf.arguments import RecordedArguments, plain_data
from torchekf.manifolds import Manifold, VectorSpace
from torchekf.parameters import Calibration

__all__ = [
    "Model",
    "MotionModel",
    "ObservationModel",
    "FunctionMotionModel",
    "FunctionObservationModel",
    "check_landmarks",
    "gather_blocks",
]


def gather_blocks(blocks: Tensor, index: Tensor) -> Tensor:
    """Select blocks per sample: out[b, j] = blocks[b, index[b, j]].

    Args:
        blocks: ``(B, K, *E)``.
        index: ``(B, K')`` long.

    Returns:
        ``(B, K', *E)``.
    """
    extra = blocks.shape[2:]
    idx = index.reshape(index.shape + (1,) * len(extra)).expand(*index.shape, *extra)
    return torch.gather(blocks, 1, idx)


def check_landmarks(landmarks, widths: tuple[int, ...] = (3,)) -> Tensor:
    """Validate known landmarks: a finite ``(K, w)`` array with K ≥ 1 and w in ``widths``.

    Args:
        landmarks: array-like ``(K, w)``.
        widths: the allowed numbers of coordinates per landmark.

    Returns:
        The landmarks as a tensor of the default dtype.
    """
    lm = torch.as_tensor(landmarks, dtype=torch.get_default_dtype())
    if lm.ndim != 2 or lm.shape[1] not in widths or lm.shape[0] == 0:
        wanted = " or ".join(f"(K, {w})" for w in widths)
        raise ValueError(f"landmarks must have shape {wanted}, got {tuple(lm.shape)}")
    if not torch.isfinite(lm).all():
        raise ValueError("landmarks must be finite")
    return lm


def _flatten_batch(t: Tensor, event_dims: int) -> tuple[Tensor, torch.Size]:
    batch = t.shape[: t.ndim - event_dims]
    return t.reshape((-1,) + tuple(t.shape[t.ndim - event_dims :])), batch


class Model(RecordedArguments, nn.Module):
    """Common base of motion and observation models (module docstring: the contract).

    Subclasses are registered by class name when they live in ``torchekf`` and are
    neither private (``_Name``) nor declared with ``register=False``.
    """

    registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, register: bool = True, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if register and cls.__module__.startswith("torchekf.") and not cls.__name__.startswith("_"):
            cls.registry[cls.__name__] = cls

    def calibration(self) -> list[Calibration]:
        """The model's named values (not its noise): units, learnable flags, spec keys.

        Returns:
            A list of :class:`~torchekf.parameters.Calibration`; empty by default.
        """
        return []

    def export_tensors(self) -> dict[str, Tensor]:
        """Derived matrices that deployed filters read (e.g. a camera's K), by kind; the
        export writes each as ``<kind>.<owner>``. Empty by default."""
        return {}

    def spec_overrides(self) -> dict[str, Any]:
        """Constructor arguments whose current values differ from the recorded ones: by
        default every calibration value that names its ``arg``."""
        return {c.arg: plain_data(c.value, c.arg) for c in self.calibration() if c.arg}

    def spec(self) -> dict[str, Any]:
        """A plain-data description that rebuilds this model with its current values.

        ``{"class": name, **constructor arguments}``: the class is its registry name
        (built-in) or its dotted import path; a constructor argument that is stored as a
        child module of the same name (e.g. ``intrinsics``) is written as that module's
        current ``spec()``; learned calibration values replace their arguments
        (:meth:`spec_overrides`).
        """
        cls = type(self)
        name = (
            cls.__name__
            if cls.registry.get(cls.__name__) is cls
            else (f"{cls.__module__}.{cls.__qualname__}")
        )
        args = self.init_args
        out: dict[str, Any] = {"class": name}
        for key, value in args.items():
            child = self._modules.get(key)
            source = (
                child if child is not None and callable(getattr(child, "spec", None)) else value
            )
            out[key] = plain_data(source, f"{cls.__name__}.{key}")
        out.update(self.spec_overrides())
        return out


class MotionModel(Model, register=False):
    """x_{t+1} = f(x_t, u_t, τ) on a state space.

    Subclasses set ``state_space`` and ``control_dim`` and implement :meth:`forward`.

    Attributes:
        state_space: the :class:`~torchekf.manifolds.Manifold` of the state.
        control_dim: size du of a control vector.
    """

    registry: ClassVar[dict[str, type]] = {}
    state_space: Manifold
    control_dim: int

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        """Propagate the state one step.

        Args:
            state: x_t, shape ``(*B, n)``.
            control: u_t, shape ``(*B, du)``.
            dt: step length τ > 0 in seconds.

        Returns:
            x_{t+1}, shape ``(*B, n)``.
        """
        raise NotImplementedError

    def jacobian(self, state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """The next state and the tangent-space Jacobian F = ∂x_{t+1}/∂x_t.

        Args:
            state: ``(*B, n)``. control: ``(*B, du)``. dt: step length.

        Returns:
            ``(x_next (*B, n), F (*B, d, d))`` with d the tangent dimension.
        """
        space = self.state_space
        x, batch = _flatten_batch(state, 1)
        u, _ = _flatten_batch(control.expand(*batch, control.shape[-1]), 1)

        def single(x1: Tensor, u1: Tensor) -> tuple[Tensor, Tensor]:
            y0 = self.forward(x1, u1, dt)

            def moved(delta: Tensor) -> Tensor:
                return space.local(y0, self.forward(space.retract(x1, delta), u1, dt))

            zero = x1.new_zeros(space.tangent_dim)
            return jacfwd(moved)(zero), y0

        jac, nxt = vmap(single)(x, u)
        return nxt.reshape(*batch, -1), jac.reshape(*batch, *jac.shape[-2:])


class ObservationModel(Model, register=False):
    """z = h(x): K measurements of size m per state (K landmarks, or K = 1).

    Subclasses set ``state_space``, ``measurement_space``, ``num_landmarks`` and
    implement :meth:`forward`; they may override :meth:`valid` (where a prediction is
    usable, e.g. the landmark is in front of the camera) and :meth:`visible` (where the
    simulator produces a measurement). ``forward`` must stay finite where ``valid`` is
    false (the filter masks those entries).
    """

    registry: ClassVar[dict[str, type]] = {}
    state_space: Manifold
    measurement_space: Manifold
    num_landmarks: int = 1

    @property
    def measurement_dim(self) -> int:
        """Size m of one measurement."""
        return self.measurement_space.dim

    def forward(self, state: Tensor) -> Tensor:
        """Predict the measurements.

        Args:
            state: ``(*B, n)``.

        Returns:
            ``(*B, K, m)``.
        """
        raise NotImplementedError

    def jacobian(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Predicted measurements and H = ∂z/∂x in the state's tangent space.

        Args:
            state: ``(B, n)`` (or ``(*B, n)`` without ``index``).
            index: optional block indices ``(B, K')``: return only those blocks. The
                filter passes the measured landmarks of a step; models with many
                landmarks override this to compute only what is asked for.

        Returns:
            ``(z (*B, K, m), H (*B, K, m, d))``, or K' blocks with ``index``.
        """
        z, jac = self._autodiff_jacobian(state)
        if index is None:
            return z, jac
        return gather_blocks(z, index), gather_blocks(jac, index)

    def _autodiff_jacobian(self, state: Tensor) -> tuple[Tensor, Tensor]:
        space, zspace = self.state_space, self.measurement_space
        x, batch = _flatten_batch(state, 1)

        def single(x1: Tensor) -> tuple[Tensor, Tensor]:
            z0 = self.forward(x1)

            def moved(delta: Tensor) -> Tensor:
                return zspace.local(z0, self.forward(space.retract(x1, delta)))

            zero = x1.new_zeros(space.tangent_dim)
            return jacfwd(moved)(zero), z0

        jac, z = vmap(single)(x)
        return z.reshape(*batch, *z.shape[-2:]), jac.reshape(*batch, *jac.shape[-3:])

    def predict(self, state: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`jacobian` and :meth:`valid` together (models override it to share work).

        Args:
            state: ``(B, n)``.
            index: optional block indices ``(B, K')``.

        Returns:
            ``(z (B, K, m), H (B, K, m, d), valid (B, K))`` (K' blocks with ``index``).
        """
        z, jac = self.jacobian(state, index)
        return z, jac, self.valid(state, index)

    def predict_rows(
        self, state: Tensor, sample: Tensor, index: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`predict` at N rows of a batch of states: row r evaluates the blocks
        ``index[r]`` at ``state[sample[r]]`` (the filter's packed update, one row per
        measured block). By default ``predict(state[sample], index)``; models override it
        to compute what the rows of one sample share once per sample.

        Args:
            state: ``(B, n)``.
            sample: each row's sample, long ``(N,)``.
            index: each row's block indices, long ``(N, K')``.

        Returns:
            ``(z (N, K', m), H (N, K', m, d), valid (N, K'))``.
        """
        return self.predict(state.index_select(0, sample), index)

    def valid(self, state: Tensor, index: Tensor | None = None) -> Tensor:
        """Where the prediction at ``state`` may be used in an update.

        Args:
            state: ``(*B, n)``.
            index: optional block indices ``(B, K')`` as in :meth:`jacobian`.

        Returns:
            bool ``(*B, K)`` (or ``(B, K')``); all true by default.
        """
        count = self.num_landmarks if index is None else index.shape[-1]
        return torch.ones(state.shape[:-1] + (count,), dtype=torch.bool, device=state.device)

    def visible(self, state: Tensor) -> Tensor:
        """Where a real sensor at the true ``state`` returns a measurement (simulation).

        Args:
            state: ``(*B, n)``.

        Returns:
            bool ``(*B, K)``; defaults to :meth:`valid`.
        """
        return self.valid(state)


class FunctionMotionModel(MotionModel, register=False):
    """Wrap a plain function ``f(state, control, dt) -> next_state`` as a motion model.

    The Jacobian comes from the generic per-sample ``torch.func`` path; ``f`` is written
    for a single sample ``(n,)`` and vmapped over batches.

    Args:
        fn: the transition function.
        state_dim: n. control_dim: du.
        state_space: optional manifold (default: ℝⁿ).
    """

    def __init__(
        self,
        fn: Callable[[Tensor, Tensor, float], Tensor],
        state_dim: int,
        control_dim: int,
        state_space: Manifold | None = None,
    ) -> None:
        super().__init__()
        self.fn = fn
        self.state_space = state_space or VectorSpace(state_dim)
        self.control_dim = int(control_dim)

    def forward(self, state: Tensor, control: Tensor, dt: float) -> Tensor:
        if state.ndim == 1:
            return self.fn(state, control, dt)
        x, batch = _flatten_batch(state, 1)
        u, _ = _flatten_batch(control.expand(*batch, control.shape[-1]), 1)
        return vmap(lambda a, b: self.fn(a, b, dt))(x, u).reshape(*batch, -1)


class FunctionObservationModel(ObservationModel, register=False):
    """Wrap a plain function ``h(state) -> (K, m)`` as an observation model.

    Args:
        fn: the measurement function on a single sample ``(n,) -> (K, m)``.
        state_space: the state manifold.
        measurement_space: the measurement manifold (size m).
        num_landmarks: K.
    """

    def __init__(
        self,
        fn: Callable[[Tensor], Tensor],
        state_space: Manifold,
        measurement_space: Manifold,
        num_landmarks: int = 1,
    ) -> None:
        super().__init__()
        self.fn = fn
        self.state_space = state_space
        self.measurement_space = measurement_space
        self.num_landmarks = int(num_landmarks)

    def forward(self, state: Tensor) -> Tensor:
        if state.ndim == 1:
            return self.fn(state)
        x, batch = _flatten_batch(state, 1)
        z = vmap(self.fn)(x)
        return z.reshape(*batch, *z.shape[-2:])
