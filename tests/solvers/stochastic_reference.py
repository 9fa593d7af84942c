"""Shared by the stochastic solvers' tests (test_perturbed.py, test_smoothed.py,
test_blackbox.py and their common contract in test_registry.py): small random problems,
and Monte Carlo estimates compared within standard errors estimated from independent
batch rows (deterministic seeds: pass/fail is reproducible).
"""

from __future__ import annotations

import numpy as np
import torch

from relax import WeightedCoverage
from solvers import Problem

F64 = torch.float64
ROWS = 24  # independent replicates: standard errors come from their spread
Z_MAX = 4.5  # standard errors allowed (deterministic seeds: pass/fail is reproducible)


def small_coverage(n: int = 4, m: int = 10, k: int = 2, lam: float = 1.0, seed: int = 0
                   ) -> tuple[Problem, torch.Tensor]:
    """A random weighted coverage with costs a fraction of each singleton value."""
    rng = np.random.default_rng(seed)
    A = rng.random((n, m)) < 0.4
    a = rng.uniform(0.5, 1.5, m)
    f = WeightedCoverage(A.astype(np.float64), a)
    single = f.gains(torch.zeros(n, dtype=F64))
    w = (torch.from_numpy(rng.uniform(0.25, 0.45, n)) * single).detach()
    return Problem(f, k=k, lam=lam), w


def modular(values: list[float], k: int = 1, lam: float = 1.0) -> Problem:
    """``f(S) = sum_{e in S} a_e``: element ``e`` alone covers target ``e`` of weight a_e."""
    f = WeightedCoverage([[e] for e in range(len(values))], np.asarray(values))
    return Problem(f, k=k, lam=lam)


def row_jacobians(solver: torch.nn.Module, w: torch.Tensor, rows: int) -> torch.Tensor:
    """``(rows, n, n)``: the estimated Jacobian ``d y_i / d w_j`` of each replicate row."""
    n = w.shape[-1]
    W = w.expand(rows, n).clone().requires_grad_(True)
    y = solver(W)
    # Rows are independent, so d(sum_r y_ri)/dW gives every row's i-th Jacobian row.
    return torch.stack([torch.autograd.grad(y[:, i].sum(), W, retain_graph=True)[0]
                        for i in range(n)], dim=1)


def assert_close_mc(est: torch.Tensor, ref: torch.Tensor, est_se: torch.Tensor,
                    ref_se: torch.Tensor | float = 0.0, slack: float = 0.0) -> None:
    """``|est - ref| <= Z_MAX * combined standard error + slack`` entrywise."""
    se = torch.sqrt(est_se**2 + torch.as_tensor(ref_se, dtype=est.dtype) ** 2)
    bound = Z_MAX * se + slack + 1e-12
    excess = (est - ref).abs() - bound
    assert bool((excess <= 0).all()), (
        f"estimate and reference differ beyond {Z_MAX} standard errors:\n"
        f"est={est}\nref={ref}\nse={se}")


def mean_se(samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return samples.mean(0), samples.std(0) / samples.shape[0] ** 0.5


def with_groups(problem: Problem, groups: list[int], capacity: int | list[int] = 1,
                k: int | None = None) -> Problem:
    """``problem`` with a partition matroid (``k`` defaults to ``problem.k``)."""
    return Problem(problem.f, k=problem.k if k is None else k, lam=problem.lam,
                   groups=groups, capacity=capacity)


def group_sums(y: torch.Tensor, groups: list[int]) -> torch.Tensor:
    """``(..., G)`` the sum of ``y`` over each group, by a plain loop."""
    ids = sorted(set(groups))
    return torch.stack([y[..., [e for e, r in enumerate(groups) if r == g]].sum(-1)
                        for g in ids], dim=-1)
