"""Perturbed CSG (solvers.perturbed): estimators against references.

* Monte Carlo Jacobians against central finite differences of the expected output
  (common random numbers, the same seed for ``w + h`` and ``w - h``), within a few
  standard errors estimated from independent batch rows; baselines, antithetic pairs.
* The Gumbel-max trick at ``k = 1`` on a modular ``f`` (the stop score 0 carries no noise).
"""

from __future__ import annotations

import functools

import pytest
import torch
from stochastic_reference import (
    ROWS,
    assert_close_mc,
    group_sums,
    mean_se,
    modular,
    row_jacobians,
    small_coverage,
    with_groups,
)

from solvers import make

F64 = torch.float64
SIGMA = 0.3


# ----------------------------------------------------------------------------- Jacobian
@functools.cache
def perturbed_fd(noise: str, h: float = 0.05, samples: int = 3000
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of E[y(w - sigma Z)], common random numbers; (mean, se)."""
    problem, w = small_coverage()
    n = problem.n
    cols = []
    for j in range(n):
        step = torch.zeros(n, dtype=F64)
        step[j] = h
        out = []
        for sign in (1.0, -1.0):
            solver = make("perturbed", problem, samples=samples, sigma=SIGMA, noise=noise,
                          seed=1234)  # one seed for w + h and w - h: common random numbers
            out.append(solver((w + sign * step).expand(ROWS, n).clone()))
        cols.append((out[0] - out[1]) / (2 * h))
    return mean_se(torch.stack(cols, dim=-1))


@pytest.mark.parametrize("noise", ["gaussian", "gumbel"])
@pytest.mark.parametrize("antithetic", [False, True])
def test_perturbed_jacobian_matches_finite_differences(noise: str, antithetic: bool) -> None:
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=2000, sigma=SIGMA, noise=noise,
                  antithetic=antithetic, seed=7)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    fd, fd_se = perturbed_fd(noise)
    assert J.diagonal().max() < -0.05  # a lower cost makes an element likelier
    # slack: the O(h^2) finite-difference bias, measured below 0.005 at h = 0.05
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


@pytest.mark.parametrize("baseline", ["unperturbed", "none"])
def test_perturbed_baselines_are_unbiased(baseline: str) -> None:
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=2000, sigma=SIGMA, baseline=baseline, seed=8)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    fd, fd_se = perturbed_fd("gaussian")
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


def test_perturbed_baseline_reduces_variance() -> None:
    problem, w = small_coverage()
    spread = {}
    for baseline in ("mean", "none"):
        solver = make("perturbed", problem, samples=200, sigma=SIGMA, baseline=baseline,
                      seed=9)
        spread[baseline] = row_jacobians(solver, w, ROWS).std(0).mean()
    assert spread["mean"] < 0.7 * spread["none"]


@pytest.mark.parametrize(("noise", "antithetic"), [("gaussian", False), ("gumbel", True)])
def test_leave_one_out_baseline_is_unbiased_with_few_samples(noise: str, antithetic: bool
                                                              ) -> None:
    # With 4 samples a baseline that included the sample itself would shrink J by 1/4
    # (1/2 for two antithetic pairs); leave-one-(group-)out keeps it unbiased.
    problem, w = small_coverage()
    solver = make("perturbed", problem, samples=4, sigma=SIGMA, noise=noise,
                  antithetic=antithetic, seed=10)
    J, J_se = mean_se(row_jacobians(solver, w, 40 * ROWS).reshape(ROWS, 40, 4, 4).mean(1))
    fd, fd_se = perturbed_fd(noise)
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)


def test_antithetic_pairs_are_quantile_reflections() -> None:
    problem, w = small_coverage()
    like = w.expand(3, 4)
    for noise, cdf in [("gaussian", lambda z: torch.special.ndtr(z)),
                       ("gumbel", lambda z: torch.exp(-torch.exp(-z)))]:
        solver = make("perturbed", problem, samples=6, noise=noise, antithetic=True, seed=0)
        z, grad_nu = solver.noise(like)
        assert z.shape == (6, 3, 4)
        torch.testing.assert_close(cdf(z[:3]) + cdf(z[3:]), torch.ones_like(z[:3]))
        expected = z if noise == "gaussian" else 1 - torch.exp(-z)
        torch.testing.assert_close(grad_nu, expected)


# ------------------------------------------------------------------ Gumbel-max identity
def gumbel_max_expectation(a: torch.Tensor, w: torch.Tensor, lam: float, sigma: float
                           ) -> torch.Tensor:
    """E[y] for k = 1, modular f, Gumbel costs: softmax(s/b) * P(max_e s_e + b G_e > 0)."""
    beta = 2 * lam * sigma
    s = (a - 2 * lam * w) / beta
    return torch.softmax(s, -1) * (1 - torch.exp(-torch.exp(s).sum(-1, keepdim=True)))


@pytest.mark.parametrize("antithetic", [False, True])
def test_perturbed_gumbel_k1_modular_is_the_gumbel_max_trick(antithetic: bool) -> None:
    a = torch.tensor([1.0, 0.8, 1.5, 0.4], dtype=F64)
    problem = modular(a.tolist(), k=1, lam=1.0)
    w = torch.tensor([0.5, 0.3, 0.6, 0.1], dtype=F64)
    sigma = 0.4
    solver = make("perturbed", problem, samples=4000, sigma=sigma, noise="gumbel",
                  antithetic=antithetic, seed=11)
    W = w.expand(ROWS, 4).clone().requires_grad_(True)
    y_mean, y_se = mean_se(solver(W).detach())
    expected = gumbel_max_expectation(a, w, 1.0, sigma)
    assert_close_mc(y_mean, expected, y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    exact = torch.autograd.functional.jacobian(
        lambda v: gumbel_max_expectation(a, v, 1.0, sigma), w)
    assert_close_mc(J, exact, J_se)


# ------------------------------------------------------------------- partition matroid
GROUPS = [0, 1, 0, 1]  # elements 0 and 2 share a robot; unconstrained CSG often takes both


@functools.cache
def grouped_fd(h: float = 0.05, samples: int = 3000) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of E[y(w - sigma Z)] under the groups, common random numbers."""
    base, w = small_coverage(seed=1)
    problem = with_groups(base, GROUPS)
    n = problem.n
    cols = []
    for j in range(n):
        step = torch.zeros(n, dtype=F64)
        step[j] = h
        out = [make("perturbed", problem, samples=samples, sigma=SIGMA, seed=4321)(
            (w + sign * step).expand(ROWS, n).clone()) for sign in (1.0, -1.0)]
        cols.append((out[0] - out[1]) / (2 * h))
    return mean_se(torch.stack(cols, dim=-1))


def test_perturbed_with_groups_is_feasible_and_its_jacobian_matches_finite_differences(
        ) -> None:
    base, w = small_coverage(seed=1)
    problem = with_groups(base, GROUPS)
    free = make("perturbed", base, samples=2000, sigma=SIGMA, seed=3)(w)
    solver = make("perturbed", problem, samples=2000, sigma=SIGMA, seed=3)
    y = solver(w)
    assert float(group_sums(free, GROUPS)[0]) > 1.2  # the constraint binds...
    assert bool((group_sums(y, GROUPS) <= 1 + 1e-12).all())  # ...and holds on average
    assert bool(problem.is_feasible(y))
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    fd, fd_se = grouped_fd()
    assert J.diagonal().max() < -0.05
    assert_close_mc(J, fd, J_se, fd_se, slack=0.005)
    # the forward is the mean of the constrained CSG at the perturbed costs
    W = w.expand(3, 4).clone()
    z, _ = make("perturbed", problem, samples=4, sigma=SIGMA, seed=5).noise(W)
    picks = make("csg", problem)((W - SIGMA * z).reshape(-1, 4)).reshape(4, 3, 4)
    got = make("perturbed", problem, samples=4, sigma=SIGMA, seed=5)(W)
    torch.testing.assert_close(got, picks.mean(0))
