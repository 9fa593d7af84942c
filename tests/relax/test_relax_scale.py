"""Sparse scale: O(nnz) memory for coverage with a million incidences."""

from __future__ import annotations

import resource
import sys
import time

import numpy as np
import scipy.sparse as sp
import torch

from relax import ProbabilisticCoverage, WeightedCoverage

F64 = torch.float64


def _peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # Linux reports KiB


def _random_incidence(n: int, m: int, nnz: int, seed: int) -> sp.csr_array:
    rng = np.random.default_rng(seed)
    # Draw a few extra pairs, drop repeats, keep exactly nnz distinct incidences.
    flat = np.unique(rng.integers(0, n * m, size=int(nnz * 1.01), dtype=np.int64))
    flat = rng.permutation(flat)[:nnz]
    assert flat.size == nnz
    return sp.csr_array((np.ones(nnz), (flat // m, flat % m)), shape=(n, m))


def test_weighted_coverage_at_a_million_incidences():
    n, m, nnz = 10_000, 100_000, 1_000_000
    incidence = _random_incidence(n, m, nnz, seed=0)
    weights = np.random.default_rng(1).random(m)
    before = _peak_rss_bytes()
    start = time.perf_counter()
    f = WeightedCoverage(incidence, weights)
    assert f.nnz == nnz
    # The largest per-row intermediate is a padded copy of the entries: O(nnz), never n * m.
    assert f._segments.padded_size() <= 2 * nnz
    x = torch.rand(1, n, dtype=F64, generator=torch.Generator().manual_seed(2))
    x = (0.05 * x).requires_grad_()
    value = f.multilinear(x)
    gains = f.gains(x)
    (value.sum() + (gains * torch.linspace(0, 1, n, dtype=F64)).sum()).backward()
    elapsed = time.perf_counter() - start
    assert value.shape == (1,) and gains.shape == (1, n)
    assert torch.isfinite(x.grad).all()
    # Spot-check against the closed form F = sum_u a_u (1 - prod (1 - x_i)) in numpy.
    xs = x.detach().numpy()[0]
    log_miss = sp.csr_array(incidence).T @ np.log1p(-xs)
    np.testing.assert_allclose(float(value.detach()), weights @ (1 - np.exp(log_miss)),
                               rtol=1e-10)
    # gains_j = sum_{u in T_j} a_u P_u (the closed form of the design notes).
    P = np.exp(log_miss)
    np.testing.assert_allclose(gains.detach().numpy()[0], incidence @ (weights * P), rtol=1e-9)
    grew = _peak_rss_bytes() - before
    print(f"peak RSS grew by {grew / 2**20:.0f} MiB in {elapsed:.2f} s")
    assert grew < 2 * 2**30, f"peak memory grew by {grew / 2**30:.2f} GiB"
    assert elapsed < 30, f"took {elapsed:.1f} s"


def test_probabilistic_coverage_backward_at_scale():
    n, m, nnz = 5_000, 50_000, 400_000
    incidence = _random_incidence(n, m, nnz, seed=3)
    incidence.data = np.random.default_rng(4).random(nnz) * 0.5
    f = ProbabilisticCoverage(incidence)
    assert f._segments.padded_size() <= 2 * nnz
    x = torch.full((2, n), 0.01, dtype=F64, requires_grad=True)
    f.gains(x).sum().backward()
    assert x.grad.shape == (2, n) and torch.isfinite(x.grad).all()
