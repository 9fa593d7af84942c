"""Solvers for ``maximize f(x) - lam * w.x, sum(x) <= k`` behind one interface.

``make(name, problem, **options)`` builds any registered solver; ``available()`` lists
them. Discrete solvers return 0/1 masks; differentiable ones return relaxed decisions
with gradients with respect to the costs.
"""

from solvers import blackbox as _blackbox  # noqa: F401  (registers dbb)
from solvers import convex as _convex  # noqa: F401  (registers lp, concave)
from solvers import dcsg as _dcsg  # noqa: F401  (registers dcsg)
from solvers import discrete as _discrete  # noqa: F401  (registers csg, greedy, ...)
from solvers import perturbed as _perturbed  # noqa: F401  (registers perturbed)
from solvers import smoothed as _smoothed  # noqa: F401  (registers smoothed-greedy)
from solvers.base import Solver, SolverError
from solvers.problem import Problem
from solvers.registry import available, get, make, options_of, register

__all__ = [
    "Problem",
    "Solver",
    "SolverError",
    "available",
    "get",
    "make",
    "options_of",
    "register",
]
