"""D-CSG checks shared by the relax and the solver tests (test_coverage.py,
test_probabilistic.py, test_dcsg.py, test_dcsg_fused.py): small problems, and the
hand-differentiated (or compiled) D-CSG against the recorded unroll.
"""

from __future__ import annotations

import numpy as np
import torch

import relax
from solvers import Problem, make
from solvers.dcsg import unroll

F64 = torch.float64


def _dcsg_problem(rng: np.random.Generator, kind: str) -> tuple[Problem, torch.Tensor]:
    n = 9
    if kind == "coverage":
        f = relax.WeightedCoverage(rng.random((n, 25)) < 0.3, rng.uniform(0.5, 1.5, 25))
    elif kind == "probabilistic":
        P = rng.uniform(0.1, 1.0, (n, 25)) * (rng.random((n, 25)) < 0.4)
        P[1, 0] = 1.0
        f = relax.ProbabilisticCoverage(P)
    else:
        f = relax.FacilityLocation(rng.random((n, 7)))
    single = f.gains(torch.zeros(n, dtype=F64))
    W = torch.from_numpy(rng.uniform(0.1, 0.9, (3, n))) * single
    return Problem(f, k=4, lam=0.8), W


def _check_fused_against_unroll(problem: Problem, W: torch.Tensor, tau: float, hard: bool,
                                noise: bool, rng: np.random.Generator,
                                compiled: bool = False) -> None:
    """The hand-differentiated D-CSG (``compiled``: the kernels of solvers.dcsg_fused)
    against the recorded :func:`unroll`: values and gradients along a random probe."""
    solver = make("dcsg", problem, tau=tau, hard=hard, noise=noise, seed=3, fused=compiled)
    w = W.clone().requires_grad_()
    assert solver.plan(w) == ("fused" if compiled else "torch")
    x = solver(w)
    assert x.grad_fn is not None
    # A solver seeded alike draws the same noise as the call above.
    solver_ref = make("dcsg", problem, tau=tau, hard=hard, noise=noise, seed=3)
    w_ref = W.clone().requires_grad_()
    x_ref = unroll(problem, w_ref, tau, hard, solver_ref._noise(W) if noise else None)
    torch.testing.assert_close(x, x_ref, rtol=1e-12, atol=1e-12)
    probe = torch.from_numpy(rng.standard_normal(x.shape))
    (g,) = torch.autograd.grad((x * probe).sum(), w)
    (g_ref,) = torch.autograd.grad((x_ref * probe).sum(), w_ref)
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-9)


def _instance(rng: np.random.Generator, n: int, m: int, density: float, k: int,
              batch: tuple[int, ...] = (3,), lam: float = 0.8
              ) -> tuple[Problem, torch.Tensor]:
    f = relax.WeightedCoverage(rng.random((n, m)) < density, rng.uniform(0.5, 1.5, m))
    single = f.gains(torch.zeros(n, dtype=F64))
    W = torch.from_numpy(rng.uniform(0.1, 0.9, batch + (n,))) * single
    return Problem(f, k=k, lam=lam), W


def _random_groups(rng: np.random.Generator, n: int, sizes: tuple[int, int] = (1, 5)
                   ) -> np.ndarray:
    """Each element's group id: consecutive runs of ``sizes[0]..sizes[1]`` elements, in a
    random order (so groups are not contiguous blocks of indices)."""
    ids, g = [], 0
    while len(ids) < n:
        ids.extend([g] * int(rng.integers(sizes[0], sizes[1] + 1)))
        g += 1
    ids = np.asarray(ids[:n])
    return ids[rng.permutation(n)] if n else ids


def _grouped_problem(rng: np.random.Generator, kind: str, n: int = 9, k: int = 4,
                     batch: tuple[int, ...] = (3,)) -> tuple[Problem, torch.Tensor]:
    """A small problem with a partition matroid: groups of 1-5 elements, capacities 1 or
    2 (at random per group), costs a random fraction of each singleton value."""
    if kind == "coverage":
        f = relax.WeightedCoverage(rng.random((n, 25)) < 0.3, rng.uniform(0.5, 1.5, 25))
    elif kind == "probabilistic":
        P = rng.uniform(0.1, 1.0, (n, 25)) * (rng.random((n, 25)) < 0.4)
        f = relax.ProbabilisticCoverage(P)
    else:
        f = relax.FacilityLocation(rng.random((n, 7)))
    groups = _random_groups(rng, n)
    capacity = rng.integers(1, 3, int(groups.max()) + 1)
    single = f.gains(torch.zeros(n, dtype=F64))
    W = torch.from_numpy(rng.uniform(0.1, 0.9, batch + (n,))) * single
    return Problem(f, k=k, lam=0.8, groups=groups, capacity=capacity), W
