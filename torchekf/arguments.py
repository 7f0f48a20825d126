"""Objects that remember how they were built: the basis of specs from constructor arguments.

A class deriving from :class:`RecordedArguments` records, for every instance, the
arguments its constructor was called with (defaults filled in), so that a plain-data
description can be written without any code in the class: the arguments, converted by
:func:`plain_data`, rebuild the object. This is how every model of the library (and a
user's) exports itself.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torch import Tensor

__all__ = ["RecordedArguments", "constructor_arguments", "plain_data"]


def plain_data(value: Any, where: str) -> Any:
    """``value`` as YAML-ready plain data (tensors → nested lists, objects with a ``spec()``
    — spaces, modules — → that), or a TypeError naming ``where``."""
    if isinstance(value, Tensor):
        return value.detach().cpu().tolist()
    if not isinstance(value, type) and callable(getattr(value, "spec", None)):
        return value.spec()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [plain_data(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        return {str(k): plain_data(v, f"{where}.{k}") for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(
        f"{where} is a {type(value).__name__}, not plain data (numbers, strings, lists, "
        "tensors, spaces or modules with spec()); the model cannot be exported"
    )


class RecordedArguments:
    """Mixin: an instance records the bound arguments of the constructor that built it
    (:attr:`init_args`). Each subclass's ``__init__`` is wrapped at class creation."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is not None:
            cls.__init__ = _recording_init(init)

    @property
    def init_args(self) -> dict[str, Any]:
        """Constructor argument name → value, as given (defaults filled in)."""
        args = self.__dict__.get("_init_args")
        if args is None:
            raise TypeError(f"{type(self).__name__} was built without recording its arguments")
        return args


def constructor_arguments(cls: type) -> set[str] | None:
    """The keyword arguments ``cls(...)`` accepts, following ``**kwargs`` that a
    constructor passes on to its base class; None when they end in an open ``**kwargs``."""
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        params = list(inspect.signature(init).parameters.values())[1:]
        names |= {p.name for p in params if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            return names
        if klass is RecordedArguments:
            return None
    return None


def _recording_init(init: Callable) -> Callable:
    """Wrap ``__init__`` so that the model records its bound constructor arguments.

    The outermost ``__init__`` (the class actually built) finishes last, so its
    arguments are the ones kept.
    """
    signature = inspect.signature(init)

    @functools.wraps(init)
    def wrapped(self, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        bound = signature.bind(self, *args, **kwargs)
        bound.apply_defaults()
        recorded = {}
        for i, (key, value) in enumerate(bound.arguments.items()):
            if i == 0:
                continue
            kind = signature.parameters[key].kind
            if kind is inspect.Parameter.VAR_KEYWORD:
                recorded.update(value)
            elif kind is not inspect.Parameter.VAR_POSITIONAL:
                recorded[key] = value
        object.__setattr__(self, "_init_args", recorded)

    return wrapped
