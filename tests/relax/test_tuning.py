"""relax/tuning.py: the table of cut-offs, and each function's plan read from it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import relax
from relax.tuning import TUNING, KernelPlan, Tuning, describe

CPU = torch.device("cpu")
META = torch.device("meta")


def test_every_cutoff_names_the_bench_case_that_measures_it() -> None:
    from comparisons.tooling.bench import BENCHMARKS

    rows = describe()
    assert [r["name"] for r in rows] == [f.name for f in dataclasses.fields(Tuning)]
    for row in rows:
        benchmark, _, case = row["case"].partition(" ")
        assert benchmark in BENCHMARKS and case, row
        assert row["rule"] and isinstance(row["value"], int)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "8"])
def test_a_bad_cutoff_is_a_value_error_naming_it(bad: object) -> None:
    with pytest.raises(ValueError, match="fused_call_ps: expected a non-negative int"):
        dataclasses.replace(TUNING, fused_call_ps=bad)


def _coverage(n: int = 40, m: int = 200, seed: int = 0) -> relax.WeightedCoverage:
    rng = np.random.default_rng(seed)
    return relax.WeightedCoverage(rng.random((n, m)) < 0.1, rng.uniform(0.5, 2.0, m))


def test_weighted_coverage_plan_follows_its_cutoffs() -> None:
    f = _coverage()
    small = f.plan((2, f.n), torch.float32, CPU)
    assert small.gains_vjp == "sparse-products" and small.zero_counts == "products"
    # The compiled greedy on CPU from greedy_compiled_min_elements (0) where numba is;
    # the torch loop's state otherwise: n = 40 < greedy_incremental_min_elements.
    from relax._kernels import greedy_compiled

    assert small.greedy == ("compiled" if greedy_compiled.available() else "reevaluate")
    assert f.plan((2, f.n), torch.float32, META).greedy == "reevaluate"
    width = int((f.matrix().sum(axis=0) > 0).sum()) + f.n
    assert small.block_rows == max(TUNING.sparse_min_block_rows,
                                   TUNING.sparse_block_entries // width)
    rows = TUNING.local_zero_entries // f.nnz + 1
    assert f.plan((rows, f.n), torch.float32, CPU).zero_counts == "local"
    assert f.plan((rows - 1, f.n), torch.float32, CPU).zero_counts == "products"
    assert f.plan((2, f.n), torch.float32, META).block_rows is None  # blocks on CPU only
    f.tuning = dataclasses.replace(TUNING, greedy_incremental_entries=0,
                                   greedy_incremental_min_elements=0, local_zero_entries=0,
                                   greedy_compiled_min_elements=1 << 40)
    forced = f.plan((2, f.n), torch.float32, CPU)
    assert forced.greedy == "incremental" and forced.zero_counts == "local"
    assert _coverage().plan((2, 40), torch.float32, CPU) == small  # per instance only


def test_probabilistic_plan_takes_row_products_while_they_pay() -> None:
    rng = np.random.default_rng(1)
    f = relax.ProbabilisticCoverage(rng.uniform(0.1, 0.9, (30, 400)) * (rng.random((30, 400))
                                                                        < 0.3))
    limit = f.nnz // TUNING.row_product_entries
    assert limit >= 1
    assert f.plan((1, f.n), torch.float32, CPU).gains_vjp == "row-products"
    assert f.plan((limit, f.n), torch.float64, CPU).gains_vjp == "row-products"
    assert f.plan((limit + 1, f.n), torch.float32, CPU).gains_vjp == "trees"
    assert f.plan((1, f.n), torch.float16, CPU).gains_vjp == "trees"  # float32/64 only
    padded = f.plan((1, f.n), torch.float32, CPU)
    assert padded.block_rows is not None and padded.block_rows >= 1
    # From row_product_min_nnz incidences on, any batch goes row by row.
    assert f.nnz < TUNING.row_product_min_nnz
    f.tuning = dataclasses.replace(f.tuning, row_product_min_nnz=f.nnz)
    assert f.plan((10 * limit, f.n), torch.float32, CPU).gains_vjp == "row-products"
    f.tuning = dataclasses.replace(f.tuning, row_product_min_nnz=f.nnz + 1)
    assert f.plan((10 * limit, f.n), torch.float32, CPU).gains_vjp == "trees"


def test_functions_with_one_kernel_plan_the_default() -> None:
    f = relax.FacilityLocation(np.ones((3, 4)))
    assert f.plan((5, 3), torch.float32, CPU) == KernelPlan(gains_vjp="autograd")
    assert f.block_rows(torch.zeros(5, 3)) is None


def test_plans_are_cached_per_shape_and_tuning() -> None:
    f = _coverage()
    first = f.plan((3, f.n), torch.float32, CPU)
    assert f.plan((3, f.n), torch.float32, CPU) is first
    f.tuning = dataclasses.replace(TUNING, local_zero_entries=0)
    assert f.plan((3, f.n), torch.float32, CPU) is not first
