"""Exact values, multilinear extensions and gains against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from relax_reference import (
    EXACT_CASES,
    all_masks,
    brute_gains,
    brute_multilinear,
    build,
    marginal_gains,
    random_point,
)

F64 = torch.float64


@pytest.mark.parametrize("name", EXACT_CASES)
def test_value_matches_numpy_on_every_subset(name):
    case = build(name, seed=1)
    masks = all_masks(case.f.n)
    got = case.f.value(torch.tensor(masks, dtype=F64))
    want = np.array([case.ref(m) for m in masks])
    assert got.shape == (len(masks),)
    assert got.dtype == F64
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", EXACT_CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_multilinear_matches_seed_definition(name, seed):
    case = build(name, seed=seed, n=7)
    rng = np.random.default_rng(100 + seed)
    points = np.stack([random_point(rng, case.f.n, 0.0), random_point(rng, case.f.n, 0.4),
                       random_point(rng, case.f.n, 0.8)])
    got = case.f.multilinear(torch.tensor(points, dtype=F64))
    want = np.array([brute_multilinear(case.ref, p) for p in points])
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["coverage-sparse", "probabilistic-dense", "facility-dense",
                                  "tabular-random"])
def test_multilinear_matches_seed_definition_at_n10(name):
    case = build(name, seed=5, n=10, m=12)
    x = random_point(np.random.default_rng(7), 10, 0.2)
    got = float(case.f.multilinear(torch.tensor(x, dtype=F64)))
    assert got == pytest.approx(brute_multilinear(case.ref, x), abs=1e-10)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_multilinear_agrees_with_value_on_masks(name):
    case = build(name, seed=3)
    masks = torch.tensor(all_masks(case.f.n), dtype=F64)
    torch.testing.assert_close(case.f.multilinear(masks), case.f.value(masks),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gains_on_masks_are_discrete_marginal_gains(name):
    case = build(name, seed=4)
    masks = all_masks(case.f.n)
    got = case.f.gains(torch.tensor(masks, dtype=F64))
    want = np.stack([marginal_gains(case.ref, m) for m in masks])
    assert got.shape == masks.shape
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-12)
    # Elements already in S gain exactly nothing.
    assert bool((got[torch.tensor(masks) == 1] == 0).all())


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gains_match_seed_definition(name):
    case = build(name, seed=6)
    x = random_point(np.random.default_rng(8), case.f.n, 0.3)
    got = case.f.gains(torch.tensor(x, dtype=F64))
    np.testing.assert_allclose(got.numpy(), brute_gains(case.ref, x), rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gains_equal_two_multilinear_calls(name):
    case = build(name, seed=7)
    f = case.f
    rng = np.random.default_rng(9)
    x = torch.tensor(np.stack([random_point(rng, f.n, 0.3) for _ in range(4)]), dtype=F64)
    base = f.multilinear(x)
    for j in range(f.n):
        raised = x.clone()
        raised[:, j] = 1.0
        torch.testing.assert_close(f.gains(x)[:, j], f.multilinear(raised) - base,
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_batched_shapes_match_per_instance(name):
    case = build(name, seed=8)
    f = case.f
    rng = np.random.default_rng(10)
    x = torch.tensor(np.stack([random_point(rng, f.n, 0.3) for _ in range(6)]),
                     dtype=F64).reshape(2, 3, f.n)
    mask = (x > 0.5).to(F64)
    F_b, g_b, v_b = f.multilinear(x), f.gains(x), f.value(mask)
    assert F_b.shape == (2, 3) and g_b.shape == (2, 3, f.n) and v_b.shape == (2, 3)
    for a in range(2):
        for b in range(3):
            torch.testing.assert_close(F_b[a, b], f.multilinear(x[a, b]), rtol=0, atol=1e-12)
            torch.testing.assert_close(g_b[a, b], f.gains(x[a, b]), rtol=0, atol=1e-12)
            torch.testing.assert_close(v_b[a, b], f.value(mask[a, b]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_empty_batch(name):
    f = build(name, seed=0).f
    x = torch.zeros(0, f.n, dtype=F64)
    assert f.multilinear(x).shape == (0,)
    assert f.gains(x).shape == (0, f.n)
    assert f.value(x).shape == (0,)


def test_seed_table_values():
    """The seed's Table I, read through the bit order documented by TabularFunction."""
    f = build("tabular-seed").f
    s1, s2, s3 = torch.eye(3, dtype=F64)
    assert float(f.value(s1)) == 16 and float(f.value(s2)) == 17 and float(f.value(s3)) == 25
    assert float(f.value(s1 + s2)) == 21 and float(f.value(s1 + s3)) == 37
    assert float(f.value(s2 + s3)) == 38 and float(f.value(s1 + s2 + s3)) == 41
    assert float(f.value(torch.zeros(3, dtype=F64))) == 0
    # F(1/2, 1/2, 1/2) is the plain average of the table.
    half = torch.full((3,), 0.5, dtype=F64)
    assert float(f.multilinear(half)) == pytest.approx((16 + 17 + 21 + 25 + 37 + 38 + 41) / 8)


def test_facility_ties_and_zero_columns():
    # Elements 0 and 1 tie on column 0; column 1 is all zero; column 2 has one entry.
    S = np.array([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 3.0]])
    from relax import FacilityLocation

    f = FacilityLocation(S)
    x = torch.tensor([0.5, 0.5, 0.5], dtype=F64)
    # Column 0: 2 * (1 - 1/4) + 1 * 1/8; column 2: 3 / 2.
    assert float(f.multilinear(x)) == pytest.approx(2 * 0.75 + 0.125 + 1.5, abs=1e-12)
    g = f.gains(torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    torch.testing.assert_close(g, torch.tensor([0.0, 0.0, 3.0], dtype=F64))


def test_probabilistic_coverage_with_certain_detection():
    from relax import ProbabilisticCoverage

    f = ProbabilisticCoverage(np.array([[1.0, 0.5], [1.0, 0.0], [0.0, 1.0]]), [2.0, 1.0])
    x = torch.tensor([1.0, 0.3, 0.0], dtype=F64)
    # Target 0 is certainly detected; target 1 is missed with probability 1/2.
    assert float(f.multilinear(x)) == pytest.approx(2.0 + 0.5)
    g = f.gains(x)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g, torch.tensor([0.0, 0.0, 0.5], dtype=F64))


def test_duplicate_sparse_entries_are_summed():
    """A COO matrix may repeat (i, u); its meaning is the sum, as in scipy."""
    import scipy.sparse as sp

    from relax import ProbabilisticCoverage, WeightedCoverage

    P = sp.coo_array((np.array([0.25, 0.25, 0.5]), (np.array([0, 0, 1]), np.array([0, 0, 0]))),
                     shape=(2, 1))
    f = ProbabilisticCoverage(P)
    assert float(f.value(torch.tensor([1.0, 0.0], dtype=F64))) == pytest.approx(0.5)
    assert f.nnz == 2
    twice = sp.coo_array((np.ones(2), (np.zeros(2, int), np.zeros(2, int))), shape=(1, 1))
    with pytest.raises(ValueError, match=r"^incidence"):
        WeightedCoverage(twice)
    # The caller's matrix is left as it was.
    assert P.nnz == 3


def test_index_lists_with_trailing_uncovered_targets():
    from relax import WeightedCoverage

    f = WeightedCoverage([[0, 2], [], [2, 2, 1]], weights=[1.0, 2.0, 4.0, 8.0], num_targets=4)
    assert f.m == 4 and f.nnz == 4  # the repeated 2 counts once
    masks = torch.tensor(all_masks(3), dtype=F64)
    want = [0, 5, 0, 5, 6, 7, 6, 7]
    torch.testing.assert_close(f.value(masks), torch.tensor(want, dtype=F64))
