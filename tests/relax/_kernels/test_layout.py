"""The compiled kernels' CSR layout of weighted coverage (relax._kernels.layout): unsigned
index arrays, as narrow as they fit, holding the incidence exactly, and each element's
reach (the entries a move of its factor makes stale)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from relax import WeightedCoverage
from relax._kernels.layout import index_array


def test_index_array_is_uint32_where_it_fits_and_uint64_past_it():
    values = np.array([0, 7, 3], np.int64)
    small = index_array(values, 8)
    assert small.dtype == np.uint32 and small.flags.c_contiguous
    assert small.tolist() == [0, 7, 3]
    assert index_array(values, np.iinfo(np.uint32).max).dtype == np.uint32
    wide = index_array(values, np.iinfo(np.uint32).max + 1)
    assert wide.dtype == np.uint64 and wide.tolist() == [0, 7, 3]


@pytest.mark.parametrize("seed", [0, 1])
def test_coverage_layout_holds_the_incidence_in_unsigned_arrays(seed):
    rng = np.random.default_rng(seed)
    dense = (rng.random((12, 30)) < 0.2).astype(float)
    dense[3] = 0.0  # an element covering nothing
    weights = rng.uniform(0.1, 1.0, 30)
    f = WeightedCoverage(sp.csr_array(dense), weights)
    layout = f.coverage_layout()
    assert layout.e_ptr.dtype == layout.t_ptr.dtype == np.uint64
    assert layout.e_tgt.dtype == layout.t_el.dtype == np.uint32
    covered = np.flatnonzero(dense.any(axis=0))  # the layout's targets, in order
    np.testing.assert_array_equal(layout.weights, weights[covered])
    for j in range(12):  # each element's targets, increasing
        begin, end = int(layout.e_ptr[j]), int(layout.e_ptr[j + 1])
        np.testing.assert_array_equal(covered[layout.e_tgt[begin:end]],
                                      np.flatnonzero(dense[j]))
    for u, target in enumerate(covered):  # each target's elements
        begin, end = int(layout.t_ptr[u]), int(layout.t_ptr[u + 1])
        np.testing.assert_array_equal(np.sort(layout.t_el[begin:end]),
                                      np.flatnonzero(dense[:, target]))
    np.testing.assert_allclose(layout.singleton, dense @ weights)


def test_layout_reach_counts_the_entries_over_each_elements_targets():
    # reach[j] = sum over j's targets u of |E_u|: (A A^T 1)_j, from the dense incidence.
    rng = np.random.default_rng(70)
    cover = rng.random((40, 90)) < 0.05
    cover[:, 7] = False  # a target nobody covers
    cover[3] = False  # an element without targets
    layout = WeightedCoverage(cover, rng.uniform(0.5, 1.5, 90)).coverage_layout()
    a = cover.astype(np.int64)
    np.testing.assert_array_equal(layout.reach, a @ (a.T @ np.ones(40, np.int64)))
    assert layout.reach.dtype == np.int64

