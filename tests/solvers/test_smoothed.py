"""Smoothed greedy (solvers.smoothed): Monte Carlo outputs and Jacobians against the
expectation enumerated exactly over trajectories, the exact softmax at ``k = 1`` on a
modular ``f``, the leave-one-out baseline, CSG at low temperature."""

from __future__ import annotations

import numpy as np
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

from solvers import Problem, make

F64 = torch.float64


def enumerate_expectation(problem: Problem, w: torch.Tensor, epsilon: float) -> torch.Tensor:
    """E[y] of smoothed greedy by summing over every trajectory (tiny n), differentiable."""
    f, n, lam = problem.f, problem.n, problem.lam
    stop = torch.zeros(1, dtype=w.dtype)

    def visit(chosen: tuple[int, ...], steps: int) -> torch.Tensor:
        mask = torch.zeros(n, dtype=w.dtype)
        mask[list(chosen)] = 1.0
        if steps == 0:
            return mask
        gains = (f.gains(mask) - 2 * lam * w).masked_fill(mask.bool(), -torch.inf)
        p = torch.softmax(torch.cat([gains, stop]) / epsilon, -1)
        total = p[n] * mask
        for e in range(n):
            if e not in chosen:
                total = total + p[e] * visit((*chosen, e), steps - 1)
        return total

    return visit((), problem.budget)


def test_smoothed_greedy_jacobian_matches_exact_finite_differences() -> None:
    problem, w = small_coverage(n=4, k=3)
    epsilon, h = 0.5, 1e-5
    exact = lambda v: enumerate_expectation(problem, v, epsilon)  # noqa: E731
    fd = torch.stack([(exact(w + h * e) - exact(w - h * e)) / (2 * h)
                      for e in torch.eye(4, dtype=F64)], dim=-1)
    autograd = torch.autograd.functional.jacobian(exact, w)
    torch.testing.assert_close(fd, autograd, atol=1e-7, rtol=1e-6)  # the reference itself

    solver = make("smoothed-greedy", problem, samples=2000, epsilon=epsilon, seed=3)
    W = w.expand(ROWS, 4).clone().requires_grad_(True)
    y_mean, y_se = mean_se(solver(W).detach())
    assert_close_mc(y_mean, exact(w), y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    assert J.diagonal().max() < 0
    assert_close_mc(J, fd, J_se)


def test_smoothed_greedy_leave_one_out_baseline_is_unbiased_with_two_samples() -> None:
    problem, w = small_coverage(n=4, k=3)
    exact = torch.autograd.functional.jacobian(
        lambda v: enumerate_expectation(problem, v, 0.5), w)
    solver = make("smoothed-greedy", problem, samples=2, epsilon=0.5, seed=12)
    J, J_se = mean_se(row_jacobians(solver, w, 80 * ROWS).reshape(ROWS, 80, 4, 4).mean(1))
    assert_close_mc(J, exact, J_se)


def test_smoothed_greedy_k1_modular_is_the_softmax_with_a_stop_option() -> None:
    a = torch.tensor([1.0, 0.8, 1.5, 0.4], dtype=F64)
    problem = modular(a.tolist(), k=1, lam=1.0)
    w = torch.tensor([0.5, 0.3, 0.6, 0.1], dtype=F64)
    epsilon = 0.8

    def softmax_stop(v: torch.Tensor) -> torch.Tensor:
        return torch.softmax(torch.cat([a - 2 * v, torch.zeros(1, dtype=F64)]) / epsilon,
                             -1)[:4]

    torch.testing.assert_close(enumerate_expectation(problem, w, epsilon), softmax_stop(w))
    solver = make("smoothed-greedy", problem, samples=4000, epsilon=epsilon, seed=5)
    W = w.expand(ROWS, 4).clone()
    y_mean, y_se = mean_se(solver(W))
    assert_close_mc(y_mean, softmax_stop(w), y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    assert_close_mc(J, torch.autograd.functional.jacobian(softmax_stop, w), J_se)


def test_smoothed_greedy_low_temperature_is_csg() -> None:
    problem, w = small_coverage(n=6, m=20, k=3, seed=4)
    W = w * torch.from_numpy(np.random.default_rng(4).uniform(0.3, 1.7, (16, 6)))
    y = make("smoothed-greedy", problem, samples=4, epsilon=1e-6, seed=0)(W)
    torch.testing.assert_close(y, make("csg", problem)(W))


# ------------------------------------------------------------------- partition matroid
def enumerate_grouped(problem: Problem, w: torch.Tensor, epsilon: float, groups: list[int],
                      caps: list[int], k: int) -> torch.Tensor:
    """E[y] over every trajectory when only elements whose group has room may be drawn."""
    f, n, lam = problem.f, problem.n, problem.lam
    steps = min(k, n, sum(min(c, groups.count(r)) for r, c in enumerate(caps)))
    stop = torch.zeros(1, dtype=w.dtype)

    def visit(chosen: tuple[int, ...], left: int) -> torch.Tensor:
        mask = torch.zeros(n, dtype=w.dtype)
        mask[list(chosen)] = 1.0
        open_ = [e not in chosen and sum(groups[c] == groups[e] for c in chosen)
                 < caps[groups[e]] for e in range(n)]
        if left == 0 or not any(open_):
            return mask
        gains = (f.gains(mask) - 2 * lam * w).masked_fill(~torch.tensor(open_), -torch.inf)
        p = torch.softmax(torch.cat([gains, stop]) / epsilon, -1)
        total = p[n] * mask
        for e in range(n):
            if open_[e]:
                total = total + p[e] * visit((*chosen, e), left - 1)
        return total

    return visit((), steps)


def test_smoothed_greedy_with_groups_matches_the_enumerated_expectation() -> None:
    groups, caps = [0, 1, 0, 1], [1, 2]
    base, w = small_coverage(n=4, k=3, seed=1)
    problem = with_groups(base, groups, capacity=caps)
    epsilon, h = 0.5, 1e-5
    exact = lambda v: enumerate_grouped(problem, v, epsilon, groups, caps, 3)  # noqa: E731
    fd = torch.stack([(exact(w + h * e) - exact(w - h * e)) / (2 * h)
                      for e in torch.eye(4, dtype=F64)], dim=-1)
    autograd = torch.autograd.functional.jacobian(exact, w)
    torch.testing.assert_close(fd, autograd, atol=1e-7, rtol=1e-6)  # the reference itself
    free = enumerate_expectation(base, w, epsilon)
    assert float(group_sums(free, groups)[0]) > 1.1  # without groups, group 0 often has 2
    assert float(group_sums(exact(w), groups)[0]) <= 1 + 1e-12

    solver = make("smoothed-greedy", problem, samples=2000, epsilon=epsilon, seed=4)
    W = w.expand(ROWS, 4).clone()
    y = solver(W)
    assert bool(problem.is_feasible(y).all())
    y_mean, y_se = mean_se(y)
    assert_close_mc(y_mean, exact(w), y_se)
    J, J_se = mean_se(row_jacobians(solver, w, ROWS))
    assert J.diagonal().max() < 0
    assert_close_mc(J, fd, J_se)


def test_smoothed_greedy_with_groups_low_temperature_is_the_constrained_csg() -> None:
    base, w = small_coverage(n=6, m=20, k=4, seed=4)
    problem = with_groups(base, [0, 0, 1, 1, 2, 2], capacity=[1, 2, 1])
    W = w * torch.from_numpy(np.random.default_rng(8).uniform(0.3, 1.7, (16, 6)))
    y = make("smoothed-greedy", problem, samples=4, epsilon=1e-6, seed=0)(W)
    torch.testing.assert_close(y, make("csg", problem)(W))
    assert not torch.equal(y, make("csg", base)(W))  # the groups change some decisions
