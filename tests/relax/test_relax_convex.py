"""cvxpy relaxations: DCP/DPP in the solver's problem shape, exact at 0/1, upper bounds of F."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from relax_reference import all_masks, build, random_point

from relax import NotSupportedError

F64 = torch.float64

RELAXATIONS = [
    ("coverage-dense", "lp_relaxation"),
    ("coverage-sparse", "lp_relaxation"),
    ("coverage-lists", "lp_relaxation"),
    ("probabilistic-dense", "lp_relaxation"),
    ("probabilistic-sparse", "lp_relaxation"),
    ("probabilistic-dense", "concave_relaxation"),
    ("probabilistic-sparse", "concave_relaxation"),
    ("facility-dense", "lp_relaxation"),
    ("facility-sparse", "lp_relaxation"),
]


def _layer_problem(f, relaxation: str, k: int = 2, lam: float = 0.7):
    """The problem a cvxpylayers solver would build around the relaxation."""
    x = cp.Variable(f.n)
    w = cp.Parameter(f.n)
    expr, constraints = getattr(f, relaxation)(x)
    problem = cp.Problem(cp.Maximize(expr - lam * w @ x),
                         [*constraints, x >= 0, x <= 1, cp.sum(x) <= k])
    return problem, x, w, expr, constraints


def _relaxed_value(f, relaxation: str, point: np.ndarray) -> float:
    """The relaxation at a fixed x: solve over the auxiliary variables, if any."""
    x = cp.Variable(f.n)
    expr, constraints = getattr(f, relaxation)(x)
    problem = cp.Problem(cp.Maximize(expr), [*constraints, x == point])
    problem.solve(solver=cp.CLARABEL)
    assert problem.status == cp.OPTIMAL
    return float(problem.value)


@pytest.mark.parametrize(("name", "relaxation"), RELAXATIONS)
def test_relaxation_is_dcp_and_dpp(name, relaxation):
    f = build(name, seed=21).f
    problem, _, w, expr, _ = _layer_problem(f, relaxation)
    assert expr.is_concave()
    assert problem.is_dcp()
    assert problem.is_dpp()
    w.value = np.random.default_rng(0).random(f.n)
    problem.solve(solver=cp.CLARABEL)
    assert problem.status == cp.OPTIMAL


# min(1, sum_i p_iu x_i) over-counts overlapping detections even at 0/1 points: the
# probabilistic-coverage LP is only an upper bound (tested below), not exact.
EXACT_AT_VERTICES = [r for r in RELAXATIONS if r != ("probabilistic-dense", "lp_relaxation")
                     and r != ("probabilistic-sparse", "lp_relaxation")]


@pytest.mark.parametrize(("name", "relaxation"), EXACT_AT_VERTICES)
def test_relaxation_equals_f_at_vertices(name, relaxation):
    case = build(name, seed=22, n=5)
    f = case.f
    for mask in all_masks(f.n):
        assert _relaxed_value(f, relaxation, mask) == pytest.approx(case.ref(mask), abs=1e-6)


@pytest.mark.parametrize(("name", "relaxation"),
                         [r for r in EXACT_AT_VERTICES if not r[0].startswith("facility")])
def test_closed_relaxation_at_vertices_by_substitution(name, relaxation):
    """Coverage relaxations have no auxiliary variables: evaluate with x.value set."""
    case = build(name, seed=23)
    x = cp.Variable(case.f.n)
    expr, constraints = getattr(case.f, relaxation)(x)
    assert constraints == []
    tol = 1e-9 if relaxation == "concave_relaxation" else 1e-12
    for mask in all_masks(case.f.n):
        x.value = mask
        assert float(expr.value) == pytest.approx(case.ref(mask), abs=tol)


def test_concave_relaxation_exact_with_probability_one():
    from relax import ProbabilisticCoverage

    P = np.array([[1.0, 0.3, 0.0], [1.0, 1.0, 0.0], [0.2, 0.0, 1.0]])
    a = np.array([1.0, 2.0, 3.0])
    f = ProbabilisticCoverage(P, a)
    x = cp.Variable(3)
    expr, _ = f.concave_relaxation(x)
    for mask in all_masks(3):
        x.value = mask
        want = float(f.value(torch.tensor(mask, dtype=F64)))
        assert abs(float(expr.value) - want) <= 1e-9


@pytest.mark.parametrize(("name", "relaxation"), RELAXATIONS)
def test_relaxation_upper_bounds_multilinear(name, relaxation):
    """Every relaxation here dominates F on the cube (union bound, chord, assignment)."""
    f = build(name, seed=24).f
    rng = np.random.default_rng(5)
    for _ in range(4):
        point = random_point(rng, f.n, 0.3)
        F = float(f.multilinear(torch.tensor(point, dtype=F64)))
        assert _relaxed_value(f, relaxation, point) >= F - 1e-6


@pytest.mark.parametrize("name", ["probabilistic-dense", "probabilistic-sparse"])
def test_probabilistic_lp_upper_bounds_f_at_vertices(name):
    case = build(name, seed=25)
    x = cp.Variable(case.f.n)
    expr, _ = case.f.lp_relaxation(x)
    for mask in all_masks(case.f.n):
        x.value = mask
        assert float(expr.value) >= case.ref(mask) - 1e-12


def test_probabilistic_lp_exact_for_01_probabilities():
    """With p in {0, 1} it is weighted coverage, and then the LP is exact at vertices."""
    from relax import ProbabilisticCoverage

    P = np.array([[1.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    f = ProbabilisticCoverage(P, [1.0, 2.0, 3.0])
    x = cp.Variable(3)
    expr, _ = f.lp_relaxation(x)
    for mask in all_masks(3):
        x.value = mask
        assert float(expr.value) == pytest.approx(float(f.value(torch.tensor(mask))), abs=1e-12)


def test_probabilistic_lp_is_strict_upper_bound_inside():
    from relax import ProbabilisticCoverage

    f = ProbabilisticCoverage(np.array([[0.5], [0.5]]))
    point = np.array([0.5, 0.5])
    F = float(f.multilinear(torch.tensor(point, dtype=F64)))  # 1 - 0.75^2
    assert pytest.approx(1 - 0.75**2) == F
    assert _relaxed_value(f, "lp_relaxation", point) == pytest.approx(0.5, abs=1e-7)
    assert _relaxed_value(f, "lp_relaxation", point) > F


# ------------------------------------------------------------------- capability flags
@pytest.mark.parametrize(("name", "available"), [
    ("coverage-dense", ["lp_relaxation"]),
    ("probabilistic-dense", ["lp_relaxation", "concave_relaxation"]),
    ("facility-dense", ["lp_relaxation"]),
    ("tabular-seed", []),
])
def test_capability_flags(name, available):
    f = build(name).f
    assert f.relaxations() == available
    assert f.has_lp_relaxation == ("lp_relaxation" in available)
    assert f.has_concave_relaxation == ("concave_relaxation" in available)
    assert f.exact_multilinear is True
    x = cp.Variable(f.n)
    for missing in {"lp_relaxation", "concave_relaxation"} - set(available):
        with pytest.raises(NotSupportedError) as info:
            getattr(f, missing)(x)
        message = str(info.value)
        assert missing in message
        for name_ in available:
            assert name_ in message
        if not available:
            assert "no convex relaxation" in message


def test_not_supported_is_not_implemented():
    assert issubclass(NotSupportedError, NotImplementedError)
