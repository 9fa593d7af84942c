"""Gradients of the closed forms: gradcheck, including exact 0s, 1s and p = 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from relax_reference import EXACT_CASES, brute_multilinear, build, random_point

F64 = torch.float64


def _points(n: int, seed: int) -> list[torch.Tensor]:
    rng = np.random.default_rng(seed)
    interior = 0.1 + 0.8 * rng.random(n)
    pinned = random_point(rng, n, 0.5)
    pinned[0], pinned[-1] = 1.0, 0.0  # both ends for sure
    corner = rng.integers(0, 2, n).astype(np.float64)
    return [torch.tensor(p, dtype=F64, requires_grad=True) for p in (interior, pinned, corner)]


# eps below the 1e-6 slack of as_point, so steps off 0 and 1 are accepted; the functions
# are polynomials, so the one-sided overshoot is harmless.
GRADCHECK = {"eps": 1e-7, "atol": 1e-6, "rtol": 1e-5}


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gradcheck_multilinear(name):
    f = build(name, seed=11).f
    for x in _points(f.n, 1):
        assert torch.autograd.gradcheck(f.multilinear, (x,), **GRADCHECK)


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gradcheck_gains(name):
    f = build(name, seed=12).f
    for x in _points(f.n, 2):
        assert torch.autograd.gradcheck(f.gains, (x,), **GRADCHECK)


@pytest.mark.parametrize("name", ["coverage-sparse", "probabilistic-dense", "facility-dense"])
def test_gradcheck_batched(name):
    f = build(name, seed=13).f
    rng = np.random.default_rng(3)
    x = torch.tensor(np.stack([random_point(rng, f.n, 0.4) for _ in range(4)]),
                     dtype=F64).reshape(2, 2, f.n).requires_grad_()
    assert torch.autograd.gradcheck(f.multilinear, (x,), **GRADCHECK)
    assert torch.autograd.gradcheck(f.gains, (x,), **GRADCHECK)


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


@pytest.mark.parametrize("name", EXACT_CASES)
def test_gradient_is_seed_formula(name):
    """dF/dx_i = F(x with x_i = 1) - F(x with x_i = 0) (the seed's derivative formula)."""
    case = build(name, seed=14)
    x0 = random_point(np.random.default_rng(4), case.f.n, 0.3)
    x = torch.tensor(x0, dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(case.f.multilinear(x), x)
    want = []
    for i in range(case.f.n):
        hi, lo = x0.copy(), x0.copy()
        hi[i], lo[i] = 1.0, 0.0
        want.append(brute_multilinear(case.ref, hi) - brute_multilinear(case.ref, lo))
    np.testing.assert_allclose(grad.numpy(), want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["coverage-dense", "probabilistic-sparse", "facility-dense",
                                  "tabular-seed"])
def test_second_derivatives_of_multilinear(name):
    """F is multilinear: zero diagonal Hessian; gradgradcheck passes."""
    f = build(name, seed=15).f
    x = _points(f.n, 5)[0]
    H = torch.autograd.functional.hessian(f.multilinear, x.detach())
    torch.testing.assert_close(torch.diagonal(H), torch.zeros(f.n, dtype=F64),
                               rtol=0, atol=1e-12)
    assert torch.autograd.gradgradcheck(f.multilinear, (x,), eps=1e-7, atol=1e-6)
