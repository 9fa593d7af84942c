"""Set functions over ``{0, ..., n-1}``: exact values and continuous relaxations.

Every function follows the :class:`~relax.base.SetFunction` contract: ``n``,
``value(mask)``, ``multilinear(x)``, ``gains(x)`` and, where capability flags say so,
``lp_relaxation(x)`` / ``concave_relaxation(x)`` for the cvxpylayers solvers.
"""

from relax.base import NotSupportedError, SetFunction
from relax.coverage import WeightedCoverage
from relax.facility import FacilityLocation
from relax.montecarlo import MonteCarlo
from relax.probabilistic import ProbabilisticCoverage
from relax.properties import is_monotone, is_submodular
from relax.tabular import TabularFunction

__all__ = [
    "FacilityLocation",
    "MonteCarlo",
    "NotSupportedError",
    "ProbabilisticCoverage",
    "SetFunction",
    "TabularFunction",
    "WeightedCoverage",
    "is_monotone",
    "is_submodular",
]
