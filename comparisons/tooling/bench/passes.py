"""What one pass over the incidence costs on this machine, for B3's floor table.

D-CSG's floor (:func:`.sparse.dcsg_entry_passes`) counts passes over the incidence; what a
pass costs bounds what any kernel that makes them can reach. Three passes are timed here,
compiled (numba), over the function's own layout (:meth:`relax.WeightedCoverage.
coverage_layout`), in the same rounds as the SpMV unit:

* ``gain pass``: every element's exact gain ``sum_{u in T_j} a_u P_u`` from a float32
  table of ``a P`` (``P = 1``: the values do not change the time), summed in float64 with
  the compiled kernels' loop and flags (reassociated sums, so LLVM may vectorize), which
  every D-CSG pass runs in some form (the scatter and the undo add writes to it). It is
  written out here, as the bench reads the library's public API only;
* ``scatter pass``: every element's value added into a float32 table at its targets
  (``dP_u += dz_j``, the backward's spread, in the kernels' loop): the passes that write
  at random targets (the backward's spread, the forward's update of ``a P``);
* ``index stream``: the same rows' target indices summed and nothing else: the memory
  traffic a pass cannot avoid, its bandwidth floor.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from comparisons.tooling.bench.harness import Phases, Run, Setting, clock

__all__ = ["GAIN_PASS", "INDEX_STREAM", "SCATTER_PASS", "gain_pass", "index_stream",
           "scatter_pass"]

GAIN_PASS = "one gain pass (the kernels' loop)"
SCATTER_PASS = "one scatter pass (the kernels' loop)"
INDEX_STREAM = "index stream alone"

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None

if numba is not None:
    @numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
    def _gain_pass(e_ptr: Any, e_tgt: Any, table: Any, out: Any) -> None:
        for j in range(out.shape[0]):
            acc = 0.0
            for q in range(e_ptr[j], e_ptr[j + 1]):
                acc += table[e_tgt[q]]
            out[j] = acc

    @numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
    def _scatter_pass(e_ptr: Any, e_tgt: Any, values: Any, table: Any) -> None:
        for j in range(values.shape[0]):
            step = values[j]
            for q in range(e_ptr[j], e_ptr[j + 1]):
                table[e_tgt[q]] += step

    @numba.njit(cache=True, nogil=True)
    def _index_stream(e_ptr: Any, e_tgt: Any, out: Any) -> None:
        for j in range(out.shape[0]):
            acc = 0
            for q in range(e_ptr[j], e_ptr[j + 1]):
                acc += e_tgt[q]
            out[j] = acc


def _timed(step: Any) -> Run:
    def run() -> Phases:
        start = clock()
        step()
        return {"solve": clock() - start}
    return run


def _layout(setting: Setting) -> Any:
    """``setting``'s coverage layout, ``None`` without numba or a coverage layout."""
    f = setting.problem.f
    return f.coverage_layout() if numba is not None and f.has_coverage_layout else None


def gain_pass(setting: Setting) -> Run | None:
    """One compiled pass of exact gains over ``setting``'s layout (``None`` without
    numba or a coverage layout)."""
    if (layout := _layout(setting)) is None:
        return None
    table = layout.weights.astype(np.float32)  # a P at P = 1
    out = np.empty(setting.problem.f.n, np.float64)
    return _timed(lambda: _gain_pass(layout.e_ptr, layout.e_tgt, table, out))


def scatter_pass(setting: Setting) -> Run | None:
    """One compiled pass adding each element's value into a float32 table at its targets
    (``None`` without numba or a coverage layout). The values are tiny (``1e-30``), so
    the table, which is never cleared, keeps its scale over the rounds."""
    if (layout := _layout(setting)) is None:
        return None
    table = np.zeros(layout.weights.shape[0], np.float32)
    values = np.full(setting.problem.f.n, 1e-30, np.float64)
    return _timed(lambda: _scatter_pass(layout.e_ptr, layout.e_tgt, values, table))


def index_stream(setting: Setting) -> Run | None:
    """The same rows' index reads alone (``None`` without numba or a coverage layout)."""
    if (layout := _layout(setting)) is None:
        return None
    out = np.empty(setting.problem.f.n, np.int64)
    return _timed(lambda: _index_stream(layout.e_ptr, layout.e_tgt, out))
