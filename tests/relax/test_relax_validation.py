"""Bad inputs name the argument; dtype and device follow the input."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from relax_reference import EXACT_CASES, build, random_point

from relax import FacilityLocation, ProbabilisticCoverage, TabularFunction, WeightedCoverage

F64 = torch.float64
NAN, INF = float("nan"), float("inf")


# ---------------------------------------------------------------- constructors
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


def test_tabular_size_limit_is_inclusive():
    assert TabularFunction(np.zeros(1 << 20)).n == 20


def test_zero_targets_and_zero_incidences():
    """m = 0 or nnz = 0 is a valid, identically zero, function."""
    for f in (WeightedCoverage(np.zeros((3, 0))), WeightedCoverage(np.zeros((3, 2))),
              ProbabilisticCoverage(np.zeros((2, 2))), FacilityLocation(np.zeros((2, 4)))):
        x = torch.full((2, f.n), 0.5, dtype=F64)
        assert bool((f.multilinear(x) == 0).all()) and bool((f.gains(x) == 0).all())
        assert bool((f.value(torch.ones(f.n)) == 0).all())


# ----------------------------------------------------------------- call arguments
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


# ------------------------------------------------------------------ dtype, device
@pytest.mark.parametrize("name", EXACT_CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_and_device_follow_input(name, dtype):
    f = build(name, seed=64).f
    x = torch.tensor(random_point(np.random.default_rng(1), f.n, 0.3), dtype=dtype,
                     device="cpu", requires_grad=True)
    F, g = f.multilinear(x), f.gains(x)
    v = f.value((x.detach() > 0.5).to(dtype))
    for out in (F, g, v):
        assert out.dtype == dtype and out.device.type == "cpu"
    (grad,) = torch.autograd.grad(F + g.sum(), x)
    assert grad.dtype == dtype and grad.device == x.device


@pytest.mark.parametrize("name", EXACT_CASES)
def test_float32_close_to_float64(name):
    f = build(name, seed=65).f
    rng = np.random.default_rng(2)
    x64 = torch.tensor(np.stack([random_point(rng, f.n, 0.3) for _ in range(5)]), dtype=F64)
    x32 = x64.float()
    scale = 1 + float(f.value(torch.ones(f.n, dtype=F64)).abs())
    torch.testing.assert_close(f.multilinear(x32).double(), f.multilinear(x64),
                               rtol=1e-5, atol=1e-5 * scale)
    torch.testing.assert_close(f.gains(x32).double(), f.gains(x64),
                               rtol=1e-5, atol=1e-5 * scale)
    # A function object serves both dtypes alternately (cached casts stay separate).
    torch.testing.assert_close(f.multilinear(x64), f.multilinear(x64.clone()))


def test_integer_and_bool_masks_use_default_dtype():
    f = build("coverage-dense", seed=66).f
    mask = torch.zeros(f.n, dtype=torch.int64)
    mask[0] = 1
    assert f.value(mask).dtype == torch.get_default_dtype()
    assert f.value(mask.bool()).dtype == torch.get_default_dtype()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", EXACT_CASES)
def test_cuda_matches_cpu(name):
    f = build(name, seed=67).f
    x = torch.tensor(random_point(np.random.default_rng(3), f.n, 0.3), dtype=F64)
    xc = x.cuda().requires_grad_()
    F, g = f.multilinear(xc), f.gains(xc)
    assert F.device == g.device == xc.device
    (grad,) = torch.autograd.grad(F + g.sum(), xc)
    assert grad.device == xc.device
    torch.testing.assert_close(F.detach().cpu(), f.multilinear(x))
    torch.testing.assert_close(g.detach().cpu(), f.gains(x))
