"""Batched, differentiable Lie-group utilities on plain tensors.

Submodules: :mod:`so2`, :mod:`se2`, :mod:`so3`, :mod:`se3` and :mod:`quaternion` (wxyz). Each
exposes functions such as ``exp``/``log``/``compose``/``inverse`` that broadcast over arbitrary
leading batch dims and are safe under autograd, ``torch.func.vmap`` and ``jacfwd``.
"""

from torchekf.lie import quaternion, se2, se3, so2, so3

__all__ = ["so2", "se2", "so3", "se3", "quaternion"]
