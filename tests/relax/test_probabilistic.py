"""ProbabilisticCoverage (relax.probabilistic): certain detections (p = 1) in values,
gains and gradients, its cvxpy relaxations (the LP only an upper bound, the concave one
exact at vertices), backward at scale, local gains, and the row products of the gains
VJP (in D-CSG too)."""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
import torch
from dcsg_checks import _check_fused_against_unroll
from relax_checks import GRADCHECK, _check_gains_vjp, _relaxed_value
from relax_reference import _random_incidence, all_masks, build

import relax
from relax import ProbabilisticCoverage
from relax._kernels.row_products import RowProducts
from solvers import Problem

F64 = torch.float64


def test_probabilistic_coverage_with_certain_detection():
    from relax import ProbabilisticCoverage

    f = ProbabilisticCoverage(np.array([[1.0, 0.5], [1.0, 0.0], [0.0, 1.0]]), [2.0, 1.0])
    x = torch.tensor([1.0, 0.3, 0.0], dtype=F64)
    # Target 0 is certainly detected; target 1 is missed with probability 1/2.
    assert float(f.multilinear(x)) == pytest.approx(2.0 + 0.5)
    g = f.gains(x)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g, torch.tensor([0.0, 0.0, 0.5], dtype=F64))


def test_gradient_with_every_probability_one():
    """p = 1 everywhere and x = 1 somewhere: products hit exact zeros, gradients stay exact."""
    from relax import ProbabilisticCoverage

    P = np.ones((4, 3))
    P[2, 1] = 0.0
    f = ProbabilisticCoverage(P, [1.0, 2.0, 3.0])
    for point in ([1.0, 0.0, 0.5, 1.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]):
        x = torch.tensor(point, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(f.multilinear, (x,), **GRADCHECK)
        assert torch.autograd.gradcheck(f.gains, (x,), **GRADCHECK)
        (grad,) = torch.autograd.grad(f.multilinear(x), x)
        assert torch.isfinite(grad).all()


# -------------------------------------------------------------------- cvxpy relaxations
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


# -------------------------------------------------------------------------------- scale
def test_probabilistic_coverage_backward_at_scale():
    n, m, nnz = 5_000, 50_000, 400_000
    incidence = _random_incidence(n, m, nnz, seed=3)
    incidence.data = np.random.default_rng(4).random(nnz) * 0.5
    f = ProbabilisticCoverage(incidence)
    assert f._segments.padded_size() <= 2 * nnz
    x = torch.full((2, n), 0.01, dtype=F64, requires_grad=True)
    f.gains(x).sum().backward()
    assert x.grad.shape == (2, n) and torch.isfinite(x.grad).all()


# -------------------------------------------------------------------------- local gains
def test_gains_at_with_probability_one_and_shapes():
    P = np.array([[1.0, 0.5, 0.0], [1.0, 0.0, 0.3], [0.0, 1.0, 1.0]])
    f = relax.ProbabilisticCoverage(P, [1.0, 2.0, 3.0])
    x = torch.tensor([[1.0, 0.5, 1.0], [0.0, 1.0, 0.2]], dtype=F64)
    index = torch.tensor([[0, 1, 2, 2], [2, 0, 1, 0]])
    torch.testing.assert_close(f.gains_at(x, index), f.gains(x).gather(-1, index))
    # One row and no batch; a batch of other shape falls back to gathering full gains.
    torch.testing.assert_close(f.gains_at(x[0], torch.tensor([1])), f.gains(x[0])[[1]])
    assert f.gains_at(x, torch.zeros((2, 0), dtype=torch.int64)).shape == (2, 0)
    with pytest.raises(IndexError, match="index"):
        f.gains_at(x, torch.tensor([[3], [0]]))
    with pytest.raises(TypeError, match="index"):
        f.gains_at(x, torch.tensor([[0.0], [1.0]]))


# ------------------------------------------------------------------------- row products
def _count_row_products(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = RowProducts.gains_vjp
    monkeypatch.setattr(RowProducts, "gains_vjp",
                        lambda self, x: calls.append(1) or real(self, x))
    return calls


@pytest.mark.parametrize("rows", [1, 5])
def test_probabilistic_row_products_match_autograd_and_keep_trees_at_zero_factors(rows):
    rng = np.random.default_rng(36 + rows)
    P = rng.uniform(0.05, 0.95, (12, 40)) * (rng.random((12, 40)) < 0.4)
    P[2, :5] = 1.0  # certain detections: factors 1 - x_2, zero at x_2 = 1
    weights = rng.uniform(0.5, 1.5, 40)
    weights[[3, 7]] = 0.0  # targets worth nothing (their 1 / a is never formed)
    f = relax.ProbabilisticCoverage(P, weights)
    f.tuning = dataclasses.replace(f.tuning, row_product_entries=1)  # batches row by row too
    x0 = torch.from_numpy(rng.uniform(0.0, 1.0, (rows, 12)))
    x0[:, 0] = 1.0  # an element at 1 without p = 1: no zero factor
    x0[:, 2] = 1 - 1e-9  # p = 1 entries just short of a zero factor
    x0 = x0[0] if rows == 1 else x0
    assert f.plan(tuple(x0.shape), x0.dtype, x0.device).gains_vjp == "row-products"
    _check_gains_vjp(f, x0, rng)
    # The same values as the division-free trees.
    gains, vjp = f.gains_vjp(x0)
    tree_gains, tree_vjp = relax._target_products._TargetProducts._gains_vjp(f, x0)
    v = torch.from_numpy(rng.standard_normal(x0.shape))
    torch.testing.assert_close(gains, tree_gains, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(vjp(v), tree_vjp(v), rtol=1e-9, atol=1e-9)
    # A zero factor (p = 1 at x = 1) in any row: the trees, exact there.
    x1 = x0.clone()
    x1[..., 2] = 1.0
    _check_gains_vjp(f, x1, rng)
    # Batches larger than nnz / row_product_entries keep the trees.
    f.tuning = dataclasses.replace(f.tuning, row_product_entries=f.nnz)
    x2 = torch.from_numpy(rng.uniform(0.0, 0.9, (3, 12)))
    assert f.plan(tuple(x2.shape), x2.dtype, x2.device).gains_vjp == "trees"
    _check_gains_vjp(f, x2, rng)


def test_probabilistic_row_products_edge_cases(monkeypatch):
    calls = _count_row_products(monkeypatch)
    # No entries at all; an element covering nothing and a target nobody covers.
    empty = relax.ProbabilisticCoverage(np.zeros((3, 4)))
    gains, vjp = empty.gains_vjp(torch.rand(3, dtype=F64))
    assert torch.equal(gains, torch.zeros(3, dtype=F64))
    assert torch.equal(vjp(torch.ones(3, dtype=F64)), torch.zeros(3, dtype=F64))
    sparse = relax.ProbabilisticCoverage(np.array([[0.5, 0, 0], [0, 0, 0], [0.3, 0.9, 0]]))
    _check_gains_vjp(sparse, torch.tensor([0.2, 1.0, 1.0], dtype=F64), np.random.default_rng(0))
    assert len(calls) == 2  # both through the products
    # A probability that is 1 in float32 only: at x = 1 its factor is 0 there, so float32
    # keeps the trees while float64 takes the products; both agree with float64's values.
    near = relax.ProbabilisticCoverage(np.array([[1 - 1e-10, 0.4], [0.2, 0.7]]))
    x = torch.tensor([1.0, 0.3], dtype=F64)
    calls.clear()
    want_gains, want_vjp = near.gains_vjp(x)
    assert len(calls) == 1
    gains, vjp = near.gains_vjp(x.float())
    assert len(calls) == 1
    torch.testing.assert_close(gains.double(), want_gains, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(vjp(torch.ones(2)).double(), want_vjp(torch.ones(2, dtype=F64)),
                               rtol=1e-6, atol=1e-6)


def test_probabilistic_row_products_float32_at_scale():
    rng = np.random.default_rng(42)
    probs = sp.random(600, 3000, density=0.01, random_state=42, format="csr")
    probs.data = rng.uniform(0.05, 0.99, probs.nnz)
    f = relax.ProbabilisticCoverage(probs, rng.uniform(0.5, 2.0, 3000))
    x64 = torch.from_numpy(rng.uniform(0.0, 0.95, 600))
    x64[:10] = 1.0
    v64 = torch.from_numpy(rng.standard_normal(600))
    want_gains, want_vjp = relax._target_products._TargetProducts._gains_vjp(f, x64)
    gains, vjp = f.gains_vjp(x64.float())
    torch.testing.assert_close(gains.double(), want_gains, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(vjp(v64.float()).double(), want_vjp(v64), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(("hard", "noise"), [(False, False), (True, True)])
def test_fused_dcsg_on_probabilistic_rows_equals_the_recorded_unroll(hard, noise):
    # Batch 1 and a batch evaluated row by row (row products), against autograd of the
    # bucket formula; P has certain detections, so saturated steps meet zero factors.
    rng = np.random.default_rng(43)
    P = rng.uniform(0.1, 1.0, (9, 25)) * (rng.random((9, 25)) < 0.4)
    P[1, 0] = 1.0
    f = relax.ProbabilisticCoverage(P)
    f.tuning = dataclasses.replace(f.tuning, row_product_entries=1)
    assert f.plan((3, 9), F64, torch.device("cpu")).gains_vjp == "row-products"
    problem = Problem(f, k=4, lam=0.8)
    single = f.gains(torch.zeros(9, dtype=F64))
    for W in (torch.from_numpy(rng.uniform(0.1, 0.9, 9)) * single,
              torch.from_numpy(rng.uniform(0.1, 0.9, (3, 9))) * single):
        for tau in (0.05, 0.7):
            _check_fused_against_unroll(problem, W, tau, hard, noise, rng)
