"""Typed solver options: dataclass fields with defaults, checked by name and type.

Each solver declares ``Options``, a frozen dataclass. ``parse_options`` rejects an unknown
option with a ``TypeError`` listing the valid ones, a value of the wrong type with a
``TypeError`` naming the option and its type, and calls ``Options.validate`` for value
checks (``ValueError``). The fields double as the CLI's option listing.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

import numpy as np
import torch

__all__ = ["NoOptions", "describe_options", "make_generator", "parse_options"]


@dataclasses.dataclass(frozen=True)
class NoOptions:
    """A solver without options."""

    def validate(self) -> None:
        """Nothing to check."""


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "None"
    return getattr(tp, "__name__", str(tp))


def _matches(value: Any, tp: Any) -> bool:
    origin = get_origin(tp)
    if tp is Any:
        return True
    if origin is Literal:
        return value in get_args(tp)
    if origin in (Union, types.UnionType):
        return any(_matches(value, a) for a in get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int | np.integer) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, int | float | np.integer | np.floating) and \
            not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _coerce(value: Any, tp: Any) -> Any:
    # An int given for a float field becomes a float, so repr and arithmetic agree.
    if tp is float and isinstance(value, int | np.integer | np.floating) and \
            not isinstance(value, bool):
        return float(value)
    if tp is int and isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | np.integer):  # inside a union: plain Python numbers
        return value.item()
    return value


def parse_options(options_cls: type, given: dict[str, Any], solver: str) -> Any:
    """Build ``options_cls(**given)`` after checking names and types."""
    fields = {f.name: f for f in dataclasses.fields(options_cls)}
    hints = typing.get_type_hints(options_cls)
    unknown = sorted(set(given) - set(fields))
    if unknown:
        valid = ", ".join(fields) or "none"
        raise TypeError(f"{solver}: unknown option(s) {', '.join(unknown)}; valid options: {valid}")
    values = {}
    for name, value in given.items():
        tp = hints[name]
        if not _matches(value, tp):
            raise TypeError(f"{name}: solver {solver!r} expects {_type_name(tp)}, "
                            f"got {value!r} ({type(value).__name__})")
        values[name] = _coerce(value, tp)
    opts = options_cls(**values)
    opts.validate()
    return opts


def describe_options(options_cls: type) -> list[tuple[str, str, Any]]:
    """``[(name, type, default)]`` for the CLI and docs."""
    hints = typing.get_type_hints(options_cls)
    out = []
    for f in dataclasses.fields(options_cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        out.append((f.name, _type_name(hints[f.name]), default))
    return out


def make_generator(seed: int | torch.Generator | None, device: torch.device | str = "cpu"
                   ) -> torch.Generator:
    """A generator from an int seed, an existing generator, or fresh OS entropy."""
    if isinstance(seed, torch.Generator):
        return seed
    gen = torch.Generator(device=device)
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen
