"""Blackbox CSG ``dbb`` (solvers.blackbox): the forward is CSG and the backward its formula
written out with ``make("csg")``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stochastic_reference import modular, small_coverage, with_groups

from solvers import make

F64 = torch.float64


def test_dbb_forward_is_csg_and_backward_is_the_formula_by_hand() -> None:
    # a = (3, 2, 1), lam = 1: scores a - 2w = (1.0, 1.2, 0.8) -> CSG picks element 1.
    problem = modular([3.0, 2.0, 1.0], k=1, lam=1.0)
    w = torch.tensor([1.0, 0.4, 0.1], dtype=F64, requires_grad=True)
    y = make("dbb", problem, kappa=0.5)(w)
    torch.testing.assert_close(y.detach(), torch.tensor([0.0, 1.0, 0.0], dtype=F64))
    # dL/dy = (0, 1, 0): w' = w + 0.5 (0, 1, 0) = (1.0, 0.9, 0.1), scores (1.0, 0.2, 0.8)
    # -> y' = e_0, and grad_w = -(y - y') / kappa = -((0, 1, 0) - (1, 0, 0)) / 0.5.
    (y * torch.tensor([0.0, 1.0, 0.0], dtype=F64)).sum().backward()
    torch.testing.assert_close(w.grad, torch.tensor([2.0, -2.0, 0.0], dtype=F64))


@pytest.mark.parametrize("kappa", [0.05, 0.5, 3.0])
def test_dbb_matches_the_formula_through_csg_on_a_batch(kappa: float) -> None:
    problem, w = small_coverage(n=6, m=20, k=3, seed=2)
    rng = np.random.default_rng(int(kappa * 100))
    W = (w * torch.from_numpy(rng.uniform(0.3, 1.7, (2, 3, 6)))).requires_grad_(True)
    g = torch.from_numpy(rng.normal(size=(2, 3, 6)))
    csg = make("csg", problem)
    y = make("dbb", problem, kappa=kappa)(W)
    torch.testing.assert_close(y.detach(), csg(W.detach()))
    (y * g).sum().backward()
    expected = -(csg(W.detach()) - csg(W.detach() + kappa * g)) / kappa
    torch.testing.assert_close(W.grad, expected)


def test_dbb_gradient_is_zero_when_costs_do_not_matter() -> None:
    problem, w = small_coverage(n=6, m=20, k=3, lam=0.0, seed=2)
    w = w.clone().requires_grad_(True)
    y = make("dbb", problem, kappa=1.0)(w)
    (y * torch.arange(6, dtype=F64)).sum().backward()
    assert bool((w.grad == 0).all())


def test_dbb_with_groups_goes_through_the_constrained_csg_by_hand() -> None:
    # a = (3, 2, 1), w = (1.0, 0.4, 0.1): scores a - 2w = (1.0, 1.2, 0.8). Elements 0, 1
    # share a robot (capacity 1), k = 2: CSG takes 1, then 0 is blocked -> 2: y = (0, 1, 1)
    # (without groups: (1, 1, 0)). dL/dy = (0, 1, 0), kappa = 0.5: w' = (1.0, 0.9, 0.1),
    # scores (1.0, 0.2, 0.8) -> y' = (1, 0, 1): grad = -(y - y') / 0.5 = (2, -2, 0)
    # (without groups: -((1, 1, 0) - (1, 0, 1)) / 0.5 = (0, -2, 2)).
    free = modular([3.0, 2.0, 1.0], k=2, lam=1.0)
    grouped = with_groups(free, [0, 0, 1])
    g = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    for problem, y_want, grad_want in [(grouped, [0.0, 1.0, 1.0], [2.0, -2.0, 0.0]),
                                       (free, [1.0, 1.0, 0.0], [0.0, -2.0, 2.0])]:
        w = torch.tensor([1.0, 0.4, 0.1], dtype=F64, requires_grad=True)
        y = make("dbb", problem, kappa=0.5)(w)
        assert y.detach().tolist() == y_want
        (y * g).sum().backward()
        assert w.grad.tolist() == grad_want


def test_dbb_with_groups_matches_the_formula_on_a_batch() -> None:
    base, w = small_coverage(n=6, m=20, k=4, seed=2)
    problem = with_groups(base, [0, 1, 0, 2, 1, 0], capacity=[1, 2, 1])
    rng = np.random.default_rng(6)
    W = (w * torch.from_numpy(rng.uniform(0.3, 1.7, (2, 3, 6)))).requires_grad_(True)
    g = torch.from_numpy(rng.normal(size=(2, 3, 6)))
    csg = make("csg", problem)
    y = make("dbb", problem, kappa=0.5)(W)
    torch.testing.assert_close(y.detach(), csg(W.detach()))
    assert bool(problem.is_feasible(y.detach()).all())
    (y * g).sum().backward()
    torch.testing.assert_close(W.grad, -(csg(W.detach()) - csg(W.detach() + 0.5 * g)) / 0.5)
