"""The partition-matroid contract, over every registered solver (``solvers.available()``).

A solver that declares ``supports_groups`` returns decisions that ``problem.is_feasible``
accepts (``0 <= x <= 1``, ``sum(x) <= k``, every group's sum within its capacity) on
random constrained problems: groups of 1 to 5 elements (ids interleaved), capacities 1
and 2, ``k`` the capacities' sum or less, costs of shapes ``(n,)`` and ``(2, 3, n)``, in
``train()`` and ``eval()`` mode; a differentiable one also gives a finite gradient. A
solver without the flag refuses a grouped problem at construction with
``relax.NotSupportedError`` naming itself. Whatever the flags are, the test holds: each
solver is checked on the branch its flag selects.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import relax
import solvers
from relax.base import NotSupportedError
from solvers import Problem, get, make, options_of

NAMES = sorted(solvers.available())
OWN = ("csg", "greedy", "distorted-greedy", "exact", "perturbed", "dbb", "smoothed-greedy")
INSTANCES = 3  # per solver: kinds alternate, a fresh partition and k each
F64 = torch.float64


def fast_options(name: str) -> dict[str, object]:
    """Few samples and a fixed seed where a solver has those options."""
    names = {option for option, _, _ in options_of(name)}
    opts: dict[str, object] = {}
    if "seed" in names:
        opts["seed"] = 0
    if "samples" in names:
        opts["samples"] = 8
    return opts


def random_problem(rng: np.random.Generator, index: int) -> Problem:
    """A small (probabilistic) coverage with a random partition matroid."""
    n = int(rng.integers(3, 9))
    m = 6
    if index % 2 == 0:
        P = rng.uniform(0.1, 0.9, (n, m)) * (rng.random((n, m)) < 0.5)
        P[np.arange(n), rng.integers(0, m, n)] = 0.6  # everyone detects something
        f = relax.ProbabilisticCoverage(P, weights=rng.uniform(0.5, 1.5, m))
    else:
        A = (rng.random((n, m)) < 0.4).astype(np.float64)
        A[np.arange(n), rng.integers(0, m, n)] = 1.0
        f = relax.WeightedCoverage(A, weights=rng.uniform(0.5, 1.5, m))
    sizes: list[int] = []
    while sum(sizes) < n:
        sizes.append(int(min(rng.integers(1, 6), n - sum(sizes))))
    groups = np.repeat(np.arange(len(sizes)), sizes)[rng.permutation(n)]
    caps = rng.integers(1, 3, len(sizes))
    k = None if index % 3 == 0 else int(rng.integers(1, caps.sum() + 1))
    return Problem(f, k=k, lam=float(rng.choice([0.25, 0.5, 1.0])), groups=groups,
                   capacity=caps)


def plain(problem: Problem) -> Problem:
    return Problem(problem.f, k=problem.k, lam=problem.lam)


def costs(problem: Problem, rng: np.random.Generator, shape: tuple[int, ...],
          dtype: torch.dtype) -> torch.Tensor:
    """Costs a fraction of each singleton value (some elements worth taking, some not);
    a few negative ones push greedy solvers against the capacities."""
    single = problem.f.gains(torch.zeros(problem.n, dtype=F64)).numpy()
    w = rng.uniform(-0.1, 0.8, (*shape, problem.n)) * single
    return torch.from_numpy(w).to(dtype)


def test_own_solvers_support_groups() -> None:
    for name in OWN:
        assert get(name).supports_groups, name


@pytest.mark.parametrize("name", NAMES)
def test_groups_are_honoured_or_refused(name: str) -> None:
    rng = np.random.default_rng(sum(map(ord, name)))
    cls = get(name)
    checked = 0
    for index in range(INSTANCES):
        problem = random_problem(rng, index)
        try:  # the function may lack the relaxation a convex layer needs: not our concern
            make(name, plain(problem), **fast_options(name))
        except NotSupportedError:
            continue
        if not cls.supports_groups:
            with pytest.raises(NotSupportedError, match=f"{name}: does not support"):
                make(name, problem, **fast_options(name))
            checked += 1
            continue
        solver = make(name, problem, **fast_options(name))
        for train in (True, False):
            solver.train(train)
            for shape, dtype in (((2, 3), F64), ((), torch.float32)):
                w = costs(problem, rng, shape, dtype)
                if cls.differentiable:
                    w.requires_grad_(True)
                x = solver(w)
                assert x.shape == w.shape and x.dtype == dtype, (name, shape)
                ok = problem.is_feasible(x.detach())
                assert bool(ok.all()), (name, train, problem, w.tolist(), x.tolist())
                if cls.differentiable and train:
                    (x * torch.linspace(-1, 1, problem.n, dtype=dtype)).sum().backward()
                    assert w.grad is not None and bool(torch.isfinite(w.grad).all()), name
                checked += 1
    assert checked >= 1, f"{name}: no instance could be built"
