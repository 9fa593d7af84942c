"""Bad inputs name the argument (relax.validation): constructors and calls; points within
round-off of the cube, array-like inputs and integer masks are accepted; ``check=False``
skips the value checks only."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from relax_reference import EXACT_CASES, build, random_point

import relax
from relax import FacilityLocation, ProbabilisticCoverage, TabularFunction, WeightedCoverage

F64 = torch.float64
NAN, INF = float("nan"), float("inf")


# ------------------------------------------------------------------------- constructors
@pytest.mark.parametrize(("make", "exc", "pattern"), [
    (lambda: WeightedCoverage(np.array([[1.0, 2.0]])), ValueError, "^incidence"),
    (lambda: WeightedCoverage(np.array([[1.0, 0.5]])), ValueError, "^incidence"),
    (lambda: WeightedCoverage(np.array([[1.0, -1.0]])), ValueError, "^incidence"),
    (lambda: WeightedCoverage(np.array([[1.0, NAN]])), ValueError, "^incidence"),
    (lambda: WeightedCoverage(sp.csr_array(np.array([[1.0, 3.0]]))), ValueError, "^incidence"),
    (lambda: WeightedCoverage(np.ones(3)), ValueError, "^incidence"),
    (lambda: WeightedCoverage("abc"), TypeError, "^incidence"),
    (lambda: WeightedCoverage(np.array([["a", "b"]])), TypeError, "^incidence"),
    (lambda: WeightedCoverage([[0, 1], [-1]]), ValueError, "^incidence"),
    (lambda: WeightedCoverage([[0.5]]), TypeError, "^incidence"),
    (lambda: WeightedCoverage([[0, 3]], num_targets=2), ValueError, "^num_targets"),
    (lambda: WeightedCoverage(np.eye(2), num_targets=3), ValueError, "^num_targets"),
    (lambda: WeightedCoverage(np.eye(2), [1.0, -1.0]), ValueError, "^weights"),
    (lambda: WeightedCoverage(np.eye(2), [1.0, NAN]), ValueError, "^weights"),
    (lambda: WeightedCoverage(np.eye(2), [1.0, INF]), ValueError, "^weights"),
    (lambda: WeightedCoverage(np.eye(2), [1.0, 2.0, 3.0]), ValueError, "^weights"),
    (lambda: WeightedCoverage(np.eye(2), ["a", "b"]), TypeError, "^weights"),
    # n = 0: an empty ground set, in every input form
    (lambda: WeightedCoverage(np.zeros((0, 3))), ValueError, "^incidence"),
    (lambda: WeightedCoverage(sp.csr_array((0, 3))), ValueError, "^incidence"),
    (lambda: WeightedCoverage([]), ValueError, "^incidence"),
    (lambda: ProbabilisticCoverage(np.zeros((0, 2))), ValueError, "^probs"),
    (lambda: FacilityLocation(np.zeros((0, 2))), ValueError, "^similarity"),
    (lambda: ProbabilisticCoverage(np.array([[0.5, 1.5]])), ValueError, "^probs"),
    (lambda: ProbabilisticCoverage(np.array([[0.5, -0.1]])), ValueError, "^probs"),
    (lambda: ProbabilisticCoverage(np.array([[0.5, NAN]])), ValueError, "^probs"),
    (lambda: ProbabilisticCoverage(sp.csr_array(np.array([[0.5, 1.2]]))), ValueError, "^probs"),
    (lambda: ProbabilisticCoverage(np.array([[0.5]]), [-2.0]), ValueError, "^weights"),
    (lambda: FacilityLocation(np.array([[1.0, -0.5]])), ValueError, "^similarity"),
    (lambda: FacilityLocation(np.array([[1.0, INF]])), ValueError, "^similarity"),
    (lambda: FacilityLocation(sp.coo_array(np.array([[1.0, -2.0]]))), ValueError,
     "^similarity"),
    (lambda: TabularFunction([0, 1, 2]), ValueError, "^values"),
    (lambda: TabularFunction([0]), ValueError, "^values"),  # n = 0
    (lambda: TabularFunction([]), ValueError, "^values"),
    (lambda: TabularFunction([1, 2]), ValueError, "^values"),  # f(empty) != 0
    (lambda: TabularFunction([0, NAN]), ValueError, "^values"),
    (lambda: TabularFunction([[0, 1], [1, 2]]), ValueError, "^values"),
    (lambda: TabularFunction(["a", "b"]), TypeError, "^values"),
    (lambda: TabularFunction(np.zeros(1 << 21)), ValueError, "^values"),  # n = 21 > 20
])
def test_bad_constructor_arguments(make, exc, pattern):
    with pytest.raises(exc, match=pattern):
        make()


# ----------------------------------------------------------------------- call arguments
@pytest.mark.parametrize("name", EXACT_CASES)
def test_bad_call_arguments(name):
    f = build(name, seed=61).f
    n = f.n
    good = torch.full((n,), 0.5, dtype=F64)
    with pytest.raises(ValueError, match=r"^x:"):
        f.multilinear(torch.full((n + 1,), 0.5, dtype=F64))
    with pytest.raises(ValueError, match=r"^x:"):
        f.gains(torch.full((2, n - 1), 0.5, dtype=F64))
    with pytest.raises(ValueError, match=r"^x:"):
        f.multilinear(torch.tensor(0.5, dtype=F64))  # no ground-set dimension
    with pytest.raises(ValueError, match=r"^mask:"):
        f.value(torch.ones(n + 1, dtype=F64))
    for bad in (1.5, -0.2, NAN, INF):
        x = good.clone()
        x[0] = bad
        with pytest.raises(ValueError, match=r"^x:"):
            f.multilinear(x)
        with pytest.raises(ValueError, match=r"^x:"):
            f.gains(x)
    with pytest.raises(ValueError, match=r"^mask:"):
        f.value(good)  # fractional
    with pytest.raises(ValueError, match=r"^mask:"):
        f.value(torch.full((n,), 2.0, dtype=F64))
    with pytest.raises(TypeError, match=r"^x:"):
        f.multilinear("0.5")
    with pytest.raises(TypeError, match=r"^mask:"):
        f.value({1, 2})


def test_points_within_round_off_of_the_cube_are_accepted():
    f = build("coverage-dense", seed=62).f
    x = torch.full((f.n,), 0.5, dtype=F64)
    x[0], x[1] = 1 + 1e-9, -1e-9
    assert torch.isfinite(f.multilinear(x))


def test_array_like_inputs():
    case = build("facility-dense", seed=63)
    f = case.f
    x = random_point(np.random.default_rng(0), f.n, 0.3)
    torch.testing.assert_close(f.multilinear(x), f.multilinear(torch.tensor(x)))
    torch.testing.assert_close(f.multilinear(list(x)), f.multilinear(torch.tensor(x)))
    mask = (x > 0.5).astype(int)
    assert float(f.value(list(mask))) == pytest.approx(case.ref(mask))
    assert float(f.value(torch.tensor(mask, dtype=torch.bool))) == pytest.approx(case.ref(mask))


def test_integer_and_bool_masks_use_default_dtype():
    f = build("coverage-dense", seed=66).f
    mask = torch.zeros(f.n, dtype=torch.int64)
    mask[0] = 1
    assert f.value(mask).dtype == torch.get_default_dtype()
    assert f.value(mask.bool()).dtype == torch.get_default_dtype()


# --------------------------------------------------------------------- unchecked points
def test_check_false_skips_value_checks_only():
    f = relax.WeightedCoverage([[0, 1], [1, 2], [2]])
    bad = torch.tensor([0.5, 2.0, float("nan")], dtype=F64)
    for method in (f.gains, f.multilinear):
        with pytest.raises(ValueError, match="x"):
            method(bad)
        method(bad, check=False)  # the caller vouches for its points
        with pytest.raises(ValueError, match="shape"):
            method(torch.zeros(4, dtype=F64), check=False)
    with pytest.raises(ValueError, match="x"):
        f.gains_at(bad, torch.tensor([0]))
    f.gains_at(bad, torch.tensor([0]), check=False)
    # Lists and integer tensors still go through the full conversion.
    torch.testing.assert_close(f.gains([0, 1, 0], check=False), f.gains(torch.tensor([0., 1, 0])))


@pytest.mark.parametrize("make", [
    lambda v: v,  # plain
    lambda v: v.clone().requires_grad_(),  # an autograd leaf: numpy reads its storage
    lambda v: torch.stack([v, v], -1)[:, 0],  # a strided view
    lambda v: v.to(torch.bfloat16),  # no numpy dtype: through torch
    lambda v: v.to(torch.complex64).conj(),  # a conjugate view numpy cannot share
])
def test_all_finite_on_every_tensor_kind(make):
    from relax.validation import all_finite

    finite = torch.tensor([0.0, -1.5, 3.0e4])
    assert all_finite(make(finite))
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert not all_finite(make(torch.tensor([0.0, bad, 1.0])))
