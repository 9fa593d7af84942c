"""Compiling the CPU kernels before anything is timed.

numba compiles a kernel at its first call with a given type signature, or loads it from
its on-disk cache (``__pycache__`` beside the module) when one matches. On a fresh clone
that takes seconds, inside whatever call comes first: the first training batch of a
sweep's first cell, whose per-batch times then read hundreds of times the others.
:func:`warm_up` makes those first calls on tiny problems: the compiled greedy (every
greedy solver, weighted and probabilistic coverage) and D-CSG's compiled kernels
(forward and backward, with and without groups), in float32 and float64.
"""

from __future__ import annotations

import numpy as np
import torch

from relax import ProbabilisticCoverage, WeightedCoverage
from solvers import dcsg_fused
from solvers.problem import Problem
from solvers.registry import make

__all__ = ["warm_up"]

_GREEDY = ("csg", "greedy", "distorted-greedy")


def warm_up() -> None:
    """Run every compiled kernel once on a 3-element problem (float32 and float64), so
    later calls find it compiled. Draws no random numbers; a no-op without numba."""
    incidence = np.array([[1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 1, 1]], dtype=bool)
    functions = (WeightedCoverage(incidence, np.array([1.0, 2.0, 1.0, 0.5])),
                 ProbabilisticCoverage(0.5 * incidence))
    with torch.no_grad():
        for f in functions:
            for dtype in (torch.float32, torch.float64):
                w = torch.full((2, f.n), 0.1, dtype=dtype)
                plain = Problem(f, k=2, lam=1.0)
                if f.has_compiled_greedy:
                    for name in _GREEDY:
                        make(name, plain, compiled=True)(w)
                if f.has_coverage_layout and dcsg_fused.available():
                    grouped = Problem(f, k=2, lam=1.0, groups=[0, 0, 1], capacity=1)
                    for problem in (plain, grouped):
                        with torch.enable_grad():
                            leaf = w.clone().requires_grad_()
                            make("dcsg", problem, fused=True, noise=False)(leaf).sum().backward()
