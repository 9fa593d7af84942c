"""A flat name -> solver-class registry that ``make`` and the CLI read.

Adding a solver of your own::

    from solvers import Solver, register

    @register
    class MySolver(Solver):
        name = "my-solver"
        description = "what it does, one line"
        differentiable = True
        def _solve(self, w): ...

    make("my-solver", problem)

Registered solvers are picked up by the registry contract tests automatically.
"""

from __future__ import annotations

from typing import Any

from solvers.base import Solver
from solvers.options import describe_options
from solvers.problem import Problem

__all__ = ["available", "get", "make", "options_of", "register"]

_REGISTRY: dict[str, type[Solver]] = {}


def register(cls: type[Solver]) -> type[Solver]:
    """Class decorator: add a :class:`Solver` subclass under ``cls.name``."""
    if not (isinstance(cls, type) and issubclass(cls, Solver)):
        raise TypeError(f"register: expected a Solver subclass, got {cls!r}")
    if not cls.name or not cls.description:
        raise ValueError(f"register: {cls.__name__} needs a non-empty name and description")
    existing = _REGISTRY.get(cls.name)
    if existing is not None and existing is not cls:
        raise ValueError(f"register: the name {cls.name!r} is taken by {existing.__name__}")
    _REGISTRY[cls.name] = cls
    return cls


def get(name: str) -> type[Solver]:
    """The solver class registered under ``name``."""
    if not isinstance(name, str):
        raise TypeError(f"name: expected a solver name (str), got {type(name).__name__}")
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"name: unknown solver {name!r}; available: "
                         f"{', '.join(sorted(_REGISTRY))}") from None


def make(name: str, problem: Problem, **options: Any) -> Solver:
    """Build the solver ``name`` for ``problem`` with typed ``options``."""
    return get(name)(problem, **options)


def available() -> dict[str, str]:
    """``{name: one-line description}`` of every registered solver, sorted by name."""
    return {name: _REGISTRY[name].description for name in sorted(_REGISTRY)}


def options_of(name: str) -> list[tuple[str, str, Any]]:
    """``[(option, type, default)]`` of the solver ``name``."""
    return describe_options(get(name).Options)
