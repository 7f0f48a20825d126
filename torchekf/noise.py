"""Covariance modules, positive definite by construction.

Two parameterisations, both returning a lower Cholesky factor ``L`` with Σ = L Lᵀ:

* :class:`DiagonalCovariance` — Σ = diag(σ)², σ = σ_min + exp(s) with s the learnable
  "log-std" (the floor σ_min keeps Σ away from singular); ``fixed`` entries keep their
  initial σ (e.g. a small known jitter on states that carry no physical noise).
* :class:`FullCovariance` — L = diag(ℓ)(I + N), ℓ_i = ℓ_min + exp(s_i), N strictly
  lower triangular and free: the off-diagonal parameters N_ij = L_ij / L_ii are
  dimensionless (O(correlation)) whatever the units of the state, so an optimiser sees
  parameters of one scale.

Learned values are reported as standard deviations (what people tune) and as full
matrices (what deployed filters read).
"""

from __future__ import annotations

from abc import abstractmethod

import torch
from torch import Tensor, nn

from torchekf.parameters import Positive, register_value

__all__ = ["Covariance", "DiagonalCovariance", "FullCovariance", "covariance_from_spec"]


def _as_float_tensor(value, name: str) -> Tensor:
    t = torch.as_tensor(value)
    if not torch.is_floating_point(t):
        t = t.to(torch.get_default_dtype())
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


class Covariance(nn.Module):
    """Base class of covariance modules of a fixed dimension ``dim``."""

    dim: int
    learnable: bool

    @abstractmethod
    def cholesky(self) -> Tensor:
        """Lower Cholesky factor L of Σ = L Lᵀ. Returns ``(dim, dim)``."""

    def matrix(self) -> Tensor:
        """The covariance Σ = L Lᵀ. Returns ``(dim, dim)``."""
        chol = self.cholesky()
        return chol @ chol.mT

    def std(self) -> Tensor:
        """Marginal standard deviations sqrt(diag Σ). Returns ``(dim,)``."""
        return torch.linalg.vector_norm(self.cholesky(), dim=-1)

    def forward(self) -> Tensor:
        return self.matrix()

    @abstractmethod
    def spec(self) -> dict:
        """A plain-data description that rebuilds this module (learned values included)."""


class DiagonalCovariance(Covariance):
    """Diagonal covariance Σ = diag(σ)² with σ = σ_min + exp(s).

    Args:
        std: initial standard deviations σ, shape ``(dim,)``, all > ``min_std``.
        learnable: whether s is an ``nn.Parameter`` (else a buffer).
        min_std: the floor σ_min ≥ 0.
        fixed: indices of entries held at their initial σ while the others are learned
            (their gradient is zero).
    """

    def __init__(self, std, *, learnable: bool = True, min_std: float = 1e-9, fixed=()) -> None:
        super().__init__()
        std = _as_float_tensor(std, "std")
        if std.ndim != 1 or std.numel() == 0:
            raise ValueError(f"std must have shape (dim,), got shape {tuple(std.shape)}")
        if min_std < 0:
            raise ValueError(f"min_std must be >= 0, got {min_std}")
        if (std <= min_std).any():
            raise ValueError(
                f"std must be > min_std={min_std} in every entry (a covariance must be "
                f"positive definite), got {std.tolist()}"
            )
        self.dim = std.numel()
        self.learnable = bool(learnable)
        self.min_std = float(min_std)
        self.fixed = _fixed_indices(fixed, self.dim)
        log_std = Positive(self.min_std).raw(std)
        register_value(self, "log_std", log_std, self.learnable)
        mask = torch.zeros(self.dim, dtype=torch.bool)
        mask[list(self.fixed)] = True
        self.register_buffer("fixed_mask", mask)
        self.register_buffer("fixed_log_std", log_std.clone())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Files exported before ``fixed`` existed have no mask: nothing was fixed then.
        if prefix + "fixed_mask" not in state_dict and prefix + "log_std" in state_dict:
            state_dict[prefix + "fixed_mask"] = torch.zeros_like(self.fixed_mask)
            state_dict[prefix + "fixed_log_std"] = state_dict[prefix + "log_std"].clone()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def std(self) -> Tensor:
        log_std = torch.where(self.fixed_mask, self.fixed_log_std, self.log_std)
        return Positive(self.min_std)(log_std)

    def cholesky(self) -> Tensor:
        return torch.diag_embed(self.std())

    def spec(self) -> dict:
        return {
            "type": "diagonal",
            "std": self.std().detach().cpu().tolist(),
            "learnable": self.learnable,
            "min_std": self.min_std,
            "fixed": list(self.fixed),
        }

    def extra_repr(self) -> str:
        return f"dim={self.dim}, learnable={self.learnable}"


class FullCovariance(Covariance):
    """Full covariance Σ = L Lᵀ, L = diag(ℓ)(I + N), ℓ = ℓ_min + exp(s), N strictly lower.

    Args:
        matrix: initial covariance, shape ``(dim, dim)``, symmetric positive definite.
        learnable: whether the factor's entries are parameters.
        min_diag: the floor ℓ_min ≥ 0 on the diagonal of L.
    """

    def __init__(self, matrix, *, learnable: bool = True, min_diag: float = 1e-9) -> None:
        super().__init__()
        matrix = _as_float_tensor(matrix, "matrix")
        if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.shape[0] == 0:
            raise ValueError(f"matrix must have shape (dim, dim), got {tuple(matrix.shape)}")
        scale = matrix.abs().max().clamp_min(1e-300)
        if not torch.allclose(matrix, matrix.mT, rtol=0, atol=1e-12 * scale.item()):
            raise ValueError("matrix must be symmetric, got an asymmetric matrix")
        chol, info = torch.linalg.cholesky_ex(matrix)
        if info.item() != 0:
            eig = torch.linalg.eigvalsh(matrix).min().item()
            raise ValueError(
                f"matrix must be positive definite, its smallest eigenvalue is {eig:.3g}"
            )
        if min_diag < 0:
            raise ValueError(f"min_diag must be >= 0, got {min_diag}")
        if (chol.diagonal() <= min_diag).any():
            raise ValueError(f"Cholesky diagonal {chol.diagonal().tolist()} not > {min_diag}")
        self.dim = matrix.shape[0]
        self.learnable = bool(learnable)
        self.min_diag = float(min_diag)
        log_diag = Positive(self.min_diag).raw(chol.diagonal())
        unit_lower = torch.tril(chol / chol.diagonal()[:, None], -1)
        register_value(self, "log_diag", log_diag, self.learnable)
        register_value(self, "unit_lower", unit_lower, self.learnable)

    def cholesky(self) -> Tensor:
        diag = Positive(self.min_diag)(self.log_diag)
        eye = torch.eye(self.dim, dtype=diag.dtype, device=diag.device)
        return diag[:, None] * (torch.tril(self.unit_lower, -1) + eye)

    def spec(self) -> dict:
        return {
            "type": "full",
            "matrix": self.matrix().detach().cpu().tolist(),
            "learnable": self.learnable,
            "min_diag": self.min_diag,
        }

    def extra_repr(self) -> str:
        return f"dim={self.dim}, learnable={self.learnable}"


def _fixed_indices(fixed, dim: int) -> tuple[int, ...]:
    """Validate ``fixed``: distinct integer indices in [0, dim)."""
    try:
        items = list(fixed)
    except TypeError as err:
        raise ValueError(f"fixed must be a list of integer indices, got {fixed!r}") from err
    if any(isinstance(i, bool) or not isinstance(i, int) for i in items):
        raise ValueError(f"fixed must be a list of integer indices, got {fixed!r}")
    out = tuple(items)
    bad = [i for i in out if not 0 <= i < dim]
    if bad or len(set(out)) != len(out):
        raise ValueError(f"fixed must hold distinct indices in [0, {dim}), got {list(out)}")
    return tuple(sorted(out))


def covariance_from_spec(spec: dict, dim: int, name: str) -> Covariance:
    """Build a covariance module from a plain-data spec.

    Accepted keys: ``std`` (diagonal) or ``matrix`` (full), ``type`` (``diagonal`` /
    ``full``; inferred when absent), ``learnable`` (default true), ``min_std`` /
    ``min_diag``, ``fixed`` (diagonal only: indices of σ that are not learned). Exported
    specs carry both ``std`` and ``matrix``; ``type`` decides.

    Args:
        spec: the mapping.
        dim: the dimension it must have.
        name: the config path, used in error messages.
    """
    if not isinstance(spec, dict):
        raise TypeError(f"{name} must be a mapping with 'std' or 'matrix', got {spec!r}")
    allowed = {"type", "std", "matrix", "learnable", "min_std", "min_diag", "fixed"}
    unknown = set(spec) - allowed
    if unknown:
        raise ValueError(f"unknown key(s) {sorted(unknown)} in {name}; allowed: {sorted(allowed)}")
    kind = spec.get("type", "full" if "matrix" in spec and "std" not in spec else "diagonal")
    learnable = bool(spec.get("learnable", True))
    if kind == "diagonal":
        if "std" not in spec:
            raise ValueError(f"{name}: type 'diagonal' needs 'std'")
        try:
            cov = DiagonalCovariance(
                spec["std"],
                learnable=learnable,
                min_std=float(spec.get("min_std", 1e-9)),
                fixed=spec.get("fixed", ()),
            )
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from err
    elif kind == "full":
        if "matrix" not in spec:
            raise ValueError(f"{name}: type 'full' needs 'matrix'")
        if spec.get("fixed"):
            raise ValueError(f"{name}.fixed is supported by type 'diagonal' only")
        cov = FullCovariance(
            spec["matrix"], learnable=learnable, min_diag=float(spec.get("min_diag", 1e-9))
        )
    else:
        raise ValueError(f"{name}.type must be 'diagonal' or 'full', got {kind!r}")
    if cov.dim != dim:
        raise ValueError(f"{name} has dimension {cov.dim}, expected {dim}")
    return cov
