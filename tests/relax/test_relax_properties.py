"""is_submodular / is_monotone, and property tests of monotonicity and diminishing returns."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from relax_reference import SUBMODULAR_CASES, build

from relax import (
    FacilityLocation,
    MonteCarlo,
    ProbabilisticCoverage,
    TabularFunction,
    WeightedCoverage,
    is_monotone,
    is_submodular,
)

F64 = torch.float64
FAST = settings(max_examples=40, deadline=None)


# ------------------------------------------------------------- exhaustive checkers
@pytest.mark.parametrize("name", SUBMODULAR_CASES)
def test_library_functions_are_monotone_submodular(name):
    f = build(name, seed=51, n=8).f
    assert is_monotone(f)
    assert is_submodular(f)


def _table(fn, n: int) -> TabularFunction:
    return TabularFunction([fn(bin(b).count("1")) for b in range(1 << n)])


@pytest.mark.parametrize(("table", "submodular", "monotone"), [
    (_table(lambda k: k**2 / 9, 3), False, True),  # |S|^2 normalized: supermodular
    (_table(lambda k: k * (3 - k), 3), True, False),  # concave in |S|, falls after 1
    (_table(lambda k: min(k, 2), 4), True, True),  # a matroid rank function
    (_table(lambda k: float(k), 4), True, True),  # modular
    (_table(lambda k: -float(k), 3), True, False),  # modular, decreasing
    (TabularFunction([0, 1, 1, 3]), False, True),  # complementary pair
    (TabularFunction([0, -1, 2, 3]), False, False),  # only f({0}) < f(empty)
    (TabularFunction([0, 0, 0, 0]), True, True),  # constant
    (TabularFunction.seed_example(), True, True),
])
def test_hand_made_tables(table, submodular, monotone):
    assert is_submodular(table) is submodular
    assert is_monotone(table) is monotone


def test_single_violation_is_found():
    """Perturb one entry of a submodular table: the check must notice that one quadruple."""
    table = np.array([min(bin(b).count("1"), 2) for b in range(1 << 5)], dtype=np.float64)
    assert is_submodular(TabularFunction(table))
    table[0b11111] = 2.5  # the last element now adds 0.5 to a set of 4, 0 to sets of 3
    assert not is_submodular(TabularFunction(table))
    assert is_monotone(TabularFunction(table))
    table[0b10110] = 1.9  # f({1, 2, 4}) below f({1, 2}) = 2: not monotone
    assert not is_monotone(TabularFunction(table))


def test_tolerance():
    eps = 1e-7
    f = TabularFunction([0, 1, 1, 2 + eps])  # supermodular by eps
    assert not is_submodular(f, tol=1e-9)
    assert is_submodular(f, tol=1e-6)
    g = TabularFunction([0, 1, 1 - eps, 1 - 2 * eps])
    assert not is_monotone(g)
    assert is_monotone(g, tol=1e-6)


def test_checkers_refuse_large_n_and_non_functions():
    big = WeightedCoverage(np.eye(17))
    with pytest.raises(ValueError, match=r"^n:"):
        is_submodular(big)
    with pytest.raises(ValueError, match=r"^n:"):
        is_monotone(big)
    with pytest.raises(TypeError, match=r"^f:"):
        is_submodular(lambda s: 0.0)
    with pytest.raises(ValueError, match=r"^tol:"):
        is_monotone(build("tabular-seed").f, tol=-1.0)
    assert is_submodular(WeightedCoverage(np.eye(16)[:, :3]))  # n = 16 is allowed


def test_checkers_accept_monte_carlo_wrapper():
    mc = MonteCarlo(build("facility-dense", seed=52).f, samples=2)
    assert is_submodular(mc) and is_monotone(mc)


# ----------------------------------------------------------------- property tests
@st.composite
def instances(draw):
    kind = draw(st.sampled_from(["coverage", "probabilistic", "facility"]))
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    weights = rng.random(m) * 5
    if kind == "coverage":
        return WeightedCoverage((rng.random((n, m)) < 0.4).astype(float), weights)
    if kind == "probabilistic":
        P = rng.random((n, m)) * (rng.random((n, m)) < 0.6)
        P[rng.random((n, m)) < 0.2] = 1.0
        return ProbabilisticCoverage(P, weights)
    return FacilityLocation(np.round(rng.random((n, m)) * 3) * (rng.random((n, m)) < 0.7))


def _ordered_pair(draw, n):
    """x <= y coordinatewise, with exact 0s and 1s likely."""
    unit = st.one_of(st.just(0.0), st.just(1.0), st.floats(0, 1))
    a = np.array(draw(st.lists(unit, min_size=n, max_size=n)))
    b = np.array(draw(st.lists(unit, min_size=n, max_size=n)))
    return np.minimum(a, b), np.maximum(a, b)


@FAST
@given(f=instances(), data=st.data())
def test_monotone_and_diminishing_returns(f, data):
    x, y = _ordered_pair(data.draw, f.n)
    tx, ty = torch.tensor(x, dtype=F64), torch.tensor(y, dtype=F64)
    # Monotone: F(x) <= F(y) and every gain is >= 0.
    assert float(f.multilinear(tx)) <= float(f.multilinear(ty)) + 1e-10
    gx, gy = f.gains(tx), f.gains(ty)
    assert bool((gx >= -1e-10).all()) and bool((gy >= -1e-10).all())
    # Diminishing returns: gains shrink as the point grows.
    assert bool((gx >= gy - 1e-10).all())
    # Discrete version on the vertices below and above.
    mx, my = torch.tensor(np.floor(x)), torch.tensor(np.floor(y))
    assert bool((f.gains(mx) >= f.gains(my) - 1e-10).all())


@FAST
@given(f=instances())
def test_exhaustive_checks_agree_on_random_instances(f):
    assert is_monotone(f)
    assert is_submodular(f)


@FAST
@given(f=instances(), data=st.data())
def test_batched_equals_per_instance(f, data):
    b1 = data.draw(st.integers(1, 3))
    b2 = data.draw(st.integers(1, 3))
    unit = st.one_of(st.just(0.0), st.just(1.0), st.floats(0, 1))
    flat = data.draw(st.lists(unit, min_size=b1 * b2 * f.n, max_size=b1 * b2 * f.n))
    x = torch.tensor(flat, dtype=F64).reshape(b1, b2, f.n)
    F, g = f.multilinear(x), f.gains(x)
    mask = (x >= 0.5).to(F64)
    v = f.value(mask)
    assert F.shape == (b1, b2) and g.shape == (b1, b2, f.n) and v.shape == (b1, b2)
    for i in range(b1):
        for j in range(b2):
            torch.testing.assert_close(F[i, j], f.multilinear(x[i, j]), rtol=0, atol=1e-12)
            torch.testing.assert_close(g[i, j], f.gains(x[i, j]), rtol=0, atol=1e-12)
            torch.testing.assert_close(v[i, j], f.value(mask[i, j]), rtol=0, atol=1e-12)


@FAST
@given(f=instances(), data=st.data())
def test_multilinear_is_affine_in_each_coordinate(f, data):
    unit = st.floats(0, 1)
    x = np.array(data.draw(st.lists(unit, min_size=f.n, max_size=f.n)))
    j = data.draw(st.integers(0, f.n - 1))
    t = data.draw(unit)
    lo, hi, mid = x.copy(), x.copy(), x.copy()
    lo[j], hi[j], mid[j] = 0.0, 1.0, t
    F = [float(f.multilinear(torch.tensor(p, dtype=F64))) for p in (lo, hi, mid)]
    assert F[2] == pytest.approx((1 - t) * F[0] + t * F[1], abs=1e-10)
