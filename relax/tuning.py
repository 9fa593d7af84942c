"""Where the set functions and D-CSG switch kernels: one table of measured cut-offs.

Every choice between two exact kernels that compute the same thing (incremental or
re-evaluated greedy gains, blocked or whole batches, row-by-row or batched products,
compiled or torch D-CSG) compares a problem size against one field of :class:`Tuning`.
The choices are made in one place per function, its ``plan(shape, dtype, device)``
(:class:`KernelPlan`), and a field's metadata names the ``diffsub bench`` case that
measures it: B5 times both kernels on either side of the cut-offs of the greedy state,
the zero counts, the row products, D-CSG's compiled kernels and the sparse operator's
kernels, so a machine on which one no longer holds shows it in B5's table; the block
sizes and bucket merging are exercised by B2's batches.

A function reads ``f.tuning`` (the module's :data:`TUNING` unless replaced on the
instance): ``f.tuning = dataclasses.replace(f.tuning, greedy_incremental_entries=0)``
forces the incremental greedy state on ``f`` alone. The shared sparse kernels
(``bag_columns``, ``bucket_merge_padding``) read the module's
:data:`TUNING`. Results do not depend on the table beyond rounding; only speed does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["TUNING", "KernelPlan", "Tuning", "describe"]


def _cutoff(value: int, case: str, rule: str) -> Any:
    return field(default=value, metadata={"case": case, "rule": rule})


@dataclass(frozen=True)
class Tuning:
    """The measured cut-offs (sizes in entries, rows or elements; see each field's rule)."""

    greedy_incremental_entries: int = _cutoff(
        1 << 14, "B5 greedy-incremental",
        "coverage greedy_state updates gains incrementally from rows x padded entries >= "
        "this (and n >= greedy_incremental_min_elements); re-evaluates below")
    greedy_incremental_min_elements: int = _cutoff(
        200, "B5 greedy-incremental",
        "below this many elements re-evaluating every gain beats the incremental update")
    greedy_compiled_min_elements: int = _cutoff(
        0, "B5 greedy-compiled",
        "coverage greedy solvers on CPU (float32/64, numba importable) run the compiled "
        "lazy greedy from this many elements, the torch loop over the greedy state below "
        "(B5: the compiled greedy is 5-17x faster from n = 30 up)")
    tree_block_entries: int = _cutoff(
        1 << 20, "B2 dcsg (probabilistic)",
        "leave-one-out trees on CPU: blocks of about this many padded entries x rows")
    sparse_block_entries: int = _cutoff(
        1 << 20, "B2 dcsg (coverage)",
        "weighted coverage on CPU: blocks of about this many (covered targets + elements) "
        "x rows operand entries")
    sparse_min_block_rows: int = _cutoff(
        32, "B2 dcsg (coverage)", "weighted coverage never blocks below this many rows")
    local_zero_entries: int = _cutoff(
        1 << 16, "B5 zero-counts",
        "weighted coverage gains_vjp counts exact zero factors from the entries of the "
        "elements at 1 above rows x nnz > this, by two more sparse products below")
    row_product_entries: int = _cutoff(
        900, "B5 row-products",
        "probabilistic coverage gains_vjp goes row by row through sparse products for one "
        "row, or while rows x this <= nnz (or from row_product_min_nnz incidences); the "
        "leave-one-out trees otherwise")
    row_product_min_nnz: int = _cutoff(
        30_000, "B5 row-products",
        "from this many incidences probabilistic coverage goes row by row at any batch")
    # D-CSG's engines, as a cost model (picoseconds) fitted by non-negative least squares
    # to B5 fused-rows' times (the mean of two runs' fits at d04c82e; B5 prints the fit of
    # every run): the compiled kernels cost per row and step about their softmax over the
    # elements, the torch path a fixed cost per step over the incidences that its rows
    # share, plus a smaller cost per row.
    fused_call_ps: int = _cutoff(
        730_000_000, "B5 fused-rows", "compiled D-CSG: the cost of one call (all its rows)")
    fused_row_step_ps: int = _cutoff(
        2_600_000, "B5 fused-rows", "compiled D-CSG: per row and step")
    fused_element_step_ps: int = _cutoff(
        40_000, "B5 fused-rows", "compiled D-CSG: per row, step and element")
    fused_incidence_step_ps: int = _cutoff(
        0, "B5 fused-rows", "compiled D-CSG: per row, step and incidence")
    torch_step_ps: int = _cutoff(
        535_000_000, "B5 fused-rows", "torch D-CSG: per step, whatever the batch")
    torch_shared_incidence_step_ps: int = _cutoff(
        4_100, "B5 fused-rows", "torch D-CSG: per step and incidence, whatever the batch")
    torch_element_step_ps: int = _cutoff(
        56_000, "B5 fused-rows", "torch D-CSG: per row, step and element")
    torch_incidence_step_ps: int = _cutoff(
        350, "B5 fused-rows", "torch D-CSG: per row, step and incidence")
    bag_columns: int = _cutoff(
        16, "B5 bag-columns",
        "sparse products of at least this many columns on CPU go through embedding_bag, "
        "narrower ones through torch's CSR kernel")
    prefetch_min_entries: int = _cutoff(
        1 << 16, "B5 prefetch",
        "compiled D-CSG kernels prefetch each next row's index lines from this many "
        "incidences (an index array past a core's L2); below it the caches hold the rows "
        "and the hint only costs instructions")
    threads_min_entries: int = _cutoff(
        1 << 15, "B7 threads",
        "solver calls whose step touches at least this many entries (rows x f.entries, "
        "and torch's grain size) run with the cores other processes leave free where "
        "fewer than the caller's thread count (relax.threads)")
    threads_unprobed_entries: int = _cutoff(
        1 << 22, "B7 threads",
        "where the load cannot be read (no /proc), solver calls run with one intra-op "
        "thread while rows x f.entries is below this, with the caller's count from it on")
    bucket_merge_padding: int = _cutoff(
        2048, "B2 dcsg (probabilistic)",
        "neighbouring buckets of the leave-one-out trees merge when that pads at most this "
        "many extra entries (a bucket costs a few kernel launches, an entry nanoseconds)")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{f.name}: expected a non-negative int, got {value!r}")


TUNING = Tuning()


@dataclass(frozen=True)
class KernelPlan:
    """The kernels one function uses on inputs of one shape, dtype and device.

    ``block_rows``: rows per block for solvers that evaluate one batch many times (D-CSG;
    ``None``: the whole batch). ``greedy``: ``"incremental"`` or ``"reevaluate"`` gains
    in :meth:`~relax.base.SetFunction.greedy_state`, or ``"compiled"``: the greedy
    solvers run the function's compiled greedy (coverage on CPU) instead of a state.
    ``gains_vjp``: how :meth:`~relax.base.SetFunction.gains_vjp` differentiates:
    ``"autograd"``, ``"closed-form"`` (the function's own), ``"trees"`` (leave-one-out
    products), ``"row-products"`` (rows one by one; the trees where a factor is exactly
    0) or ``"sparse-products"`` (weighted coverage). ``zero_counts``: for
    ``"sparse-products"``, how exact zero factors are counted (``"local"`` or
    ``"products"``).
    """

    block_rows: int | None = None
    greedy: str = "reevaluate"
    gains_vjp: str = "autograd"
    zero_counts: str | None = None


def describe(tuning: Tuning = TUNING) -> list[dict[str, Any]]:
    """The table as rows ``{name, value, case, rule}`` (for the performance page)."""
    return [{"name": f.name, "value": getattr(tuning, f.name), "case": f.metadata["case"],
             "rule": f.metadata["rule"]} for f in dataclasses.fields(tuning)]
