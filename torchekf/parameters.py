"""Small helpers shared by the models and the noise modules for their values."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["register_value", "vector3"]


def register_value(module: nn.Module, name: str, value: Tensor, learnable: bool) -> None:
    """Store ``value`` on ``module`` as an ``nn.Parameter`` (learnable) or a buffer.

    Either way it is one state-dict entry named ``name``, so a module exports and reloads
    the same whether or not the value was learned.
    """
    if learnable:
        setattr(module, name, nn.Parameter(value))
    else:
        module.register_buffer(name, value)


def vector3(value, name: str) -> Tensor:
    """A finite ``(3,)`` tensor of the default dtype (a copy), or a ValueError naming ``name``."""
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t.clone()
