"""Regret against the best decision on expected costs, checked by brute force; the seed's
metric on hand-computed cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from comparisons.learning.metrics import (
    check_decide,
    decide,
    evaluate,
    reference_decisions,
    reference_name,
    seed_regret_per_sample,
)
from relax import TabularFunction, WeightedCoverage
from solvers import Problem

F64 = torch.float64


@pytest.fixture
def problem() -> Problem:
    # The seed's Table I, k = 2, lam = 1.
    return Problem(TabularFunction.seed_example(), k=2, lam=1.0)


def _brute_force_best(problem: Problem, w: torch.Tensor) -> torch.Tensor:
    """max over every subset of size <= k of g(S, w), one row at a time (a plain loop)."""
    n = problem.n
    best = []
    for row in w:
        values = []
        for size in range(problem.k + 1):
            for subset in itertools.combinations(range(n), size):
                mask = torch.zeros(n, dtype=F64)
                mask[list(subset)] = 1
                values.append(float(problem.value(mask, row)))
        best.append(max(values))
    return torch.tensor(best, dtype=F64)


def _random_coverage(rng: np.random.Generator, n: int = 7, m: int = 12) -> Problem:
    incidence = rng.random((n, m)) < 0.3
    return Problem(WeightedCoverage(incidence, rng.uniform(0.5, 2.0, m)), k=3, lam=1.0)


def test_regret_against_brute_force_on_random_instances() -> None:
    rng = np.random.default_rng(0)
    for trial in range(4):
        problem = _random_coverage(rng)
        value = problem.f.gains(torch.zeros(problem.n, dtype=F64))
        mu = torch.from_numpy(rng.uniform(0.1, 0.9, (6, problem.n))) * value
        w_hat = mu * torch.from_numpy(rng.uniform(0.3, 1.7, mu.shape))
        best = _brute_force_best(problem, mu)
        for rule in ("csg", "greedy", "exact"):
            rep = evaluate(problem, w_hat, mu, decide_rule=rule)
            got = problem.value(decide(problem, w_hat, rule), mu)
            expected = float((best - got).sum() / best.abs().sum())
            assert rep.regret == pytest.approx(expected, rel=1e-12, abs=1e-12), (trial, rule)
            assert rep.reference_value == pytest.approx(float(best.mean()))
            assert rep.value == pytest.approx(float(got.mean()))
            assert rep.regret >= -1e-12  # nothing beats the exact optimum
        # The exact rule on the expected costs themselves has zero regret.
        assert evaluate(problem, mu, mu, decide_rule="exact").regret == pytest.approx(0.0,
                                                                                      abs=1e-12)


def test_a_decision_that_beats_csg_lowers_regret_but_not_the_seeds_metric(problem) -> None:
    # Costs (1, 1.8, 8): CSG's doubled costs score s1 16 - 2 = 14 first, then s3
    # (37 - 16) - 16 = 5 over s2 (21 - 16) - 3.6 = 1.4: {s1, s3}, g = 37 - 9 = 28. The
    # optimum is {s2, s3}, g = 38 - 9.8 = 28.2, which CSG finds on halved costs.
    mu = torch.tensor([[1.0, 1.8, 8.0]], dtype=F64)
    best = float(_brute_force_best(problem, mu)[0])
    csg_value = float(problem.value(decide(problem, mu, "csg"), mu)[0])
    # Predicted costs halved undo CSG's factor 2: CSG on them is naive greedy on mu.
    half = mu / 2
    better = float(problem.value(decide(problem, half, "csg"), mu)[0])
    assert best >= better > csg_value  # the halved prediction decides better than CSG on mu
    oracle = evaluate(problem, mu.clone(), mu)
    halved = evaluate(problem, half, mu)
    assert halved.regret < oracle.regret  # monotone in decision quality
    assert halved.regret == pytest.approx((best - better) / abs(best))
    # The seed's metric takes CSG on the true costs as best: beating it counts as regret.
    assert oracle.seed_regret == 0.0
    assert halved.seed_regret == pytest.approx((better - csg_value) / csg_value)
    assert halved.seed_regret > oracle.seed_regret


def test_regret_is_a_ratio_of_sums_and_signed() -> None:
    # Two samples whose per-sample ratios would be dominated by a tiny denominator.
    problem = Problem(TabularFunction.seed_example(), k=2, lam=1.0)
    mu = torch.tensor([[2.0, 4.0, 1.0], [15.9, 16.9, 24.9]], dtype=F64)
    w_hat = torch.tensor([[5.0, 1.0, 1.0], [15.9, 16.9, 24.9]], dtype=F64)
    best = _brute_force_best(problem, mu)
    got = problem.value(decide(problem, w_hat), mu)
    rep = evaluate(problem, w_hat, mu)
    assert rep.regret == pytest.approx(float((best - got).sum() / best.abs().sum()))
    assert rep.abs_regret == pytest.approx(float((best - got).mean()))


def test_seed_regret_hand_computed(problem: Problem) -> None:
    # True costs (2, 4, 1): CSG picks s3 (25 - 2 = 23), then s1 (12 - 4 = 8 > 13 - 8 = 5):
    # g({s1, s3}) = 37 - 2 - 1 = 34. Predicted (5, 1, 1): CSG picks s3, then s2
    # (13 - 2 = 11 > 12 - 10 = 2): scored with true costs g({s2, s3}) = 33; regret 1/34.
    w = torch.tensor([[2.0, 4.0, 1.0]], dtype=F64)
    w_hat = torch.tensor([[5.0, 1.0, 1.0]], dtype=F64)
    assert float(seed_regret_per_sample(problem, w, w_hat)[0]) == pytest.approx(1 / 34)
    rep = evaluate(problem, w_hat, w)
    assert rep.seed_regret == pytest.approx(1 / 34) and rep.n_excluded == 0
    assert rep.mse == pytest.approx((9 + 9 + 0) / 3)


def test_seed_regret_excludes_zero_denominators(problem: Problem) -> None:
    w = torch.tensor([[100.0, 100.0, 100.0], [2.0, 4.0, 1.0]], dtype=F64)
    w_hat = torch.tensor([[1.0, 1.0, 1.0], [2.0, 4.0, 1.0]], dtype=F64)
    per = seed_regret_per_sample(problem, w, w_hat)
    assert math.isnan(float(per[0])) and float(per[1]) == 0.0
    rep = evaluate(problem, w_hat, w)
    assert rep.n_excluded == 1 and rep.n_samples == 2 and rep.seed_regret == 0.0
    # The new regret covers every sample: the first one's cheap prediction costs 162.
    assert rep.abs_regret == pytest.approx(162.0 / 2)


def test_best_known_reference_for_large_ground_sets() -> None:
    rng = np.random.default_rng(3)
    n = 30
    problem = Problem(WeightedCoverage(rng.random((n, 40)) < 0.15, rng.uniform(0.5, 2, 40)),
                      k=4, lam=1.0)
    value = problem.f.gains(torch.zeros(n, dtype=F64))
    mu = torch.from_numpy(rng.uniform(0.2, 0.9, (5, n))) * value
    star = reference_decisions(problem, mu)
    got = problem.value(star, mu)
    for rule in ("csg", "greedy", "distorted-greedy"):
        from solvers import make
        assert (got >= problem.value(make(rule, problem)(mu), mu) - 1e-12).all()
    assert reference_name(n) == "best known" and reference_name(15) == "exact"
    assert evaluate(problem, mu, mu).reference == "best known"


def test_exact_reference_for_large_grouped_ground_sets() -> None:
    """30 routes in 6 groups of 5, one each: 6^6 feasible sets, so S* is exact (and beats
    every greedy), although 2^30 subsets could not be enumerated."""
    rng = np.random.default_rng(4)
    n = 30
    f = WeightedCoverage(rng.random((n, 40)) < 0.15, rng.uniform(0.5, 2, 40))
    problem = Problem(f, lam=1.0, groups=np.arange(n) // 5)
    mu = torch.from_numpy(rng.uniform(0.2, 0.9, (3, n))) * f.gains(torch.zeros(n, dtype=F64))
    star = reference_decisions(problem, mu)
    assert bool(problem.is_feasible(star).all())
    assert reference_name(problem) == "exact" and evaluate(problem, mu, mu).reference == "exact"
    assert check_decide("exact", problem) == "exact"
    from solvers import make
    for rule in ("csg", "greedy"):
        assert (problem.value(star, mu) >= problem.value(make(rule, problem)(mu), mu)
                - 1e-12).all()
    ungrouped = Problem(f, k=6, lam=1.0)
    assert reference_name(ungrouped) == "best known"
    with pytest.raises(ValueError, match=r"decide.*n <= 25"):
        check_decide("exact", ungrouped)


def test_bad_input_names_the_argument(problem: Problem) -> None:
    w = torch.ones(4, 3, dtype=F64)
    with pytest.raises(ValueError, match="mu"):
        evaluate(problem, w, torch.ones(5, 3, dtype=F64))
    with pytest.raises(ValueError, match="w:"):
        evaluate(problem, w, w, torch.ones(4, 2, dtype=F64))
    with pytest.raises(TypeError, match="w_hat"):
        evaluate(problem, np.ones((4, 3)), w)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="decide"):
        evaluate(problem, w, w, decide_rule="lp")
    with pytest.raises(ValueError, match=r"decide.*n <= 25"):
        check_decide("exact", 26)
