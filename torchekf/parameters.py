"""Constrained values: the one place where a stored raw parameter becomes a physical value.

Every learnable quantity of the library (noise σ, lengths, masses, inertias, focal
lengths, principal points, lever arms, distortion coefficients) is stored as a raw tensor
s, an ``nn.Parameter`` when learnable and a buffer otherwise, and read through one of two
maps chosen so that the optimiser sees dimensionless values of order one:

* :class:`Positive` — v = v_min + exp(s), for quantities > v_min (σ, lengths, masses);
  a step in s is a relative change of v.
* :class:`Affine` — v = v₀ + k·s with s = 0 at the nominal v₀ and a scale k in the
  value's units (k = v₀ for a focal length: s is its relative change; k = 100 px for a
  principal point; k = 1 for lever arms and distortion coefficients).

A value may hold some entries fixed at their initial value (``fixed`` indices): they
read the stored initial value and get no gradient.

:class:`Calibration` is how a model declares one of its values to the rest of the
library (report, export, reload), with its unit and whether it is learned.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = [
    "Affine",
    "Calibration",
    "Positive",
    "positive_float",
    "register_value",
    "vector3",
]


class Positive:
    """v = v_min + exp(s) (elementwise), so v > v_min for every s.

    Args:
        floor: v_min ≥ 0.
    """

    def __init__(self, floor: float = 0.0) -> None:
        if not (math.isfinite(floor) and floor >= 0):
            raise ValueError(f"floor must be a finite number >= 0, got {floor!r}")
        self.floor = float(floor)

    def raw(self, value: Tensor) -> Tensor:
        """s = log(v − v_min). Args: value ``(*S)``, all > v_min. Returns ``(*S)``."""
        return torch.log(value - self.floor)

    def __call__(self, raw: Tensor) -> Tensor:
        """v = v_min + exp(s). Args: raw ``(*S)``. Returns ``(*S)``."""
        return self.floor + torch.exp(raw)


class Affine:
    """v = v₀ + k·s (elementwise), s = 0 at the nominal value v₀.

    Args:
        nominal: v₀, broadcastable to the value's shape.
        scale: k, in the value's units per unit of s.
    """

    def __init__(self, nominal: Tensor | float, scale: Tensor | float = 1.0) -> None:
        self.nominal = nominal
        self.scale = scale

    def __call__(self, raw: Tensor) -> Tensor:
        """v = v₀ + k·s. Args: raw ``(*S)``. Returns ``(*S)``."""
        return self.nominal + self.scale * raw


def register_value(module: nn.Module, name: str, value: Tensor, learnable: bool) -> None:
    """Store ``value`` on ``module`` as an ``nn.Parameter`` (learnable) or a buffer.

    Either way it is one state-dict entry named ``name``, so a module exports and reloads
    the same whether or not the value was learned.
    """
    if learnable:
        setattr(module, name, nn.Parameter(value))
    else:
        module.register_buffer(name, value)


@dataclass(frozen=True)
class Calibration:
    """One named value of a model, as the report, the export and the reload see it.

    Attributes:
        name: e.g. ``"fx"``, ``"baseline"``, ``"lever_arm"``.
        value: the current physical value (in the autograd graph), ``()`` or ``(k,)``.
        unit: e.g. ``"px"``, ``"m"``, ``"rad"``, ``"kg"``, ``"kg m^2"``, ``""``.
        learnable: whether training changes it.
        labels: one label per entry of a vector value (``("x", "y", "z")``), else None.
        relative_error: report errors in per cent (strictly positive scales: lengths,
            masses, focal lengths) rather than as a difference in ``unit`` (offsets,
            principal points, angles, coefficients that may be 0).
        arg: the constructor argument this value rebuilds (its spec key), or None.
    """

    name: str
    value: Tensor
    unit: str
    learnable: bool
    labels: tuple[str, ...] | None = None
    relative_error: bool = True
    arg: str | None = None

    def entries(self) -> list[tuple[str, float]]:
        """``(key, value)`` per scalar: ``name`` or ``name[label]``."""
        flat = self.value.detach().reshape(-1).tolist()
        if self.value.ndim == 0:
            return [(self.name, flat[0])]
        labels = self.labels or tuple(str(i) for i in range(len(flat)))
        return [(f"{self.name}[{label}]", v) for label, v in zip(labels, flat)]


def positive_float(value, name: str, unit: str = "") -> float:
    """``value`` as a float, or a ValueError naming ``name`` unless finite and > 0."""
    suffix = f" ({unit})" if unit else ""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0{suffix}, got {value!r}") from None
    if not (math.isfinite(out) and out > 0):
        raise ValueError(f"{name} must be a finite number > 0{suffix}, got {value!r}")
    return out


def vector3(value, name: str) -> Tensor:
    """A finite ``(3,)`` tensor of the default dtype (a copy), or a ValueError naming ``name``."""
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t.clone()


_COUNTS = {1: "one", 2: "two", 3: "three", 4: "four"}


def finite_vector(value, name: str, size: int, what: str = "") -> Tensor:
    """A finite ``(size,)`` tensor of the default dtype (a copy), or a ValueError naming
    ``name`` (and ``what`` its entries are)."""
    try:
        t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError):
        t = None
    if t is None or t.shape != (size,) or not torch.isfinite(t).all():
        count = _COUNTS.get(size, str(size))
        raise ValueError(f"{name} must be {count} finite numbers{what}, got {value!r}")
    return t.clone()


def labels_for(size: int, names: Sequence[str] = "xyz") -> tuple[str, ...]:
    """Entry labels: ``names`` when there are that many, else ``0, 1, …``."""
    return tuple(names) if len(names) == size else tuple(str(i) for i in range(size))
