"""The whole discrete greedy of (probabilistic) coverage in one compiled call (numba, CPU).

The torch loop of :func:`solvers.discrete.greedy_select` pays several kernel launches per
step. Here each row's ``budget`` steps run in one compiled loop with lazy evaluations
(Minoux 1978): every element keeps its last evaluated gain, which bounds the current one
from above, in a max-heap; only the top of the heap is evaluated afresh until a fresh
element is on top.

Exactness: the selections equal the torch path's bit for bit. That path decides near ties
(and scores near 0) from the canonical gains of
:func:`relax._kernels.coverage_state._remaining_sums`, each element's nonzero terms
``a_u c_ju P_u`` summed left to right in target order (``torch.segment_reduce`` on CPU),
and away from ties the canonical argmax is its argmax too; exact (integer) states are
canonical already. So this kernel evaluates every gain that way, in the working dtype
with no reassociation: a zero term added leaves a sum unchanged, so all terms are summed.
``P_u`` is updated in place as the states do (``0`` for unit coefficients, else
``P_u * (1 - c)`` with ``1 - c`` rounded as torch rounds it), and a score is
``alpha * gain - penalty`` rounded step by step as torch does (``alpha`` in the dtype).

Why the stale values bound: ``P_u`` only falls as the set grows (each factor lies in
``[0, 1]``, and rounding is monotone), so every term, and a sum of nonnegative terms added
in a fixed order, only falls too; so does ``alpha * gain - penalty`` for a fixed
``alpha``. For CSG and naive greedy (``alpha = 1``) the heap is keyed on stale scores
across steps. Distorted greedy's ``alpha`` grows with the step, so a stale score is no
bound; the heap keeps stale gains and is re-keyed with the step's ``alpha`` (``O(n)``) at
the start of each step. Among equal keys the lower index sits higher, so a fresh top is
the first maximum, as torch's ``max`` picks.

Rows run one after another in a plain loop (each row is independent; threads are left to
the callers).

Reference: M. Minoux, "Accelerated greedy algorithms for maximizing submodular set
functions", 1978.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
    numba = None

__all__ = ["DTYPES", "available", "greedy_rows", "singleton_gains"]

DTYPES = (torch.float32, torch.float64)


def available() -> bool:
    """Whether the compiled greedy can run (numba importable)."""
    return numba is not None


if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)

    @_jit
    def _gain(j: int, e_start: Any, e_count: Any, e_tgt: Any, coeffs: Any, weighted: Any,
              unit: bool, zero: Any) -> Any:
        """Element ``j``'s terms ``a_u c_ju P_u`` summed left to right (the canonical sum);
        ``weighted[u]`` holds ``a_u P_u`` as rounded in the dtype (one read per entry)."""
        acc = zero
        begin = e_start[j]
        for q in range(begin, begin + e_count[j]):
            u = e_tgt[q]
            term = weighted[u]
            if not unit:
                term = term * coeffs[q]
            acc = acc + term
        return acc

    @_jit
    def _gain_pair(j: int, c: int, e_start: Any, e_count: Any, e_tgt: Any, coeffs: Any,
                   weighted: Any, unit: bool, zero: Any) -> Any:
        """:func:`_gain` of ``j`` and of ``c`` in one loop: each sum keeps its own order
        (the same values), and the two independent chains of additions overlap."""
        acc_j = zero
        acc_c = zero
        bj, nj = e_start[j], e_count[j]
        bc, nc = e_start[c], e_count[c]
        common = min(nj, nc)
        for i in range(common):
            tj = weighted[e_tgt[bj + i]]
            tc = weighted[e_tgt[bc + i]]
            if not unit:
                tj = tj * coeffs[bj + i]
                tc = tc * coeffs[bc + i]
            acc_j = acc_j + tj
            acc_c = acc_c + tc
        for i in range(common, nj):
            tj = weighted[e_tgt[bj + i]]
            if not unit:
                tj = tj * coeffs[bj + i]
            acc_j = acc_j + tj
        for i in range(common, nc):
            tc = weighted[e_tgt[bc + i]]
            if not unit:
                tc = tc * coeffs[bc + i]
            acc_c = acc_c + tc
        return acc_j, acc_c

    @_jit
    def _singletons(e_start: Any, e_count: Any, e_tgt: Any, coeffs: Any, weights: Any,
                    unit: bool, zero: Any) -> Any:
        """Every element's gain at the empty set (``P = 1``), summed as :func:`_gain` sums."""
        n = e_start.shape[0]
        weighted = weights.copy()  # a_u P_u at P = 1
        out = np.empty(n, weights.dtype)
        for j in range(n):
            out[j] = _gain(j, e_start, e_count, e_tgt, coeffs, weighted, unit, zero)
        return out

    @_jit
    def _above(a: int, b: int, key: Any) -> bool:
        """Heap order: the higher key first, the lower index among equal keys."""
        return key[a] > key[b] or (key[a] == key[b] and a < b)

    @_jit
    def _sift_down(heap: Any, size: int, i: int, key: Any) -> None:
        item = heap[i]
        while True:
            child = 2 * i + 1
            if child >= size:
                break
            if child + 1 < size and _above(heap[child + 1], heap[child], key):
                child += 1
            if not _above(heap[child], item, key):
                break
            heap[i] = heap[child]
            i = child
        heap[i] = item

    @_jit
    def _heapify(heap: Any, size: int, key: Any) -> None:
        for i in range(size // 2 - 1, -1, -1):
            _sift_down(heap, size, i, key)

    @_jit
    def _greedy_kernel(e_start: Any, e_count: Any, e_tgt: Any, coeffs: Any, keep: Any,
                       weights: Any, singleton: Any, unit: bool, penalty: Any, alphas: Any,
                       rekey: bool,
                       stop: bool, groups: Any, capacity: Any, zero: Any, out: Any) -> None:
        rows, n = penalty.shape
        budget = alphas.shape[0]
        miss = np.empty(weights.shape[0], weights.dtype)
        gain = np.empty(n, weights.dtype)
        key = np.empty(n, weights.dtype)
        stamp = np.empty(n, np.int64)
        heap = np.empty(n, np.int64)
        taken = np.empty(capacity.shape[0], np.int64)
        chosen = np.empty(max(budget, 1), np.int64)  # this row's picks, to undo P after it
        miss[:] = 1
        weighted = weights.copy()  # a_u P_u, rounded as the states round it (P = 1 here)
        for r in range(rows):
            pen = penalty[r]
            picked = 0
            taken[:] = 0
            stamp[:] = 0
            size = 0
            if budget == 0:
                continue
            a = alphas[0]
            for j in range(n):
                if capacity[groups[j]] <= 0:
                    continue
                gain[j] = singleton[j]  # what _gain gives at P = 1, computed once
                key[j] = a * gain[j] - pen[j]
                heap[size] = j
                size += 1
            _heapify(heap, size, key)
            version = 0  # elements added so far; a gain is fresh when stamped with it
            for step in range(budget):
                a = alphas[step]
                if rekey and step > 0:
                    for i in range(size):
                        j = heap[i]
                        key[j] = a * gain[j] - pen[j]
                    _heapify(heap, size, key)
                while size > 0:
                    j = heap[0]
                    if taken[groups[j]] >= capacity[groups[j]]:  # its group is full: for good
                        size -= 1
                        heap[0] = heap[size]
                        _sift_down(heap, size, 0, key)
                        continue
                    if stamp[j] == version:
                        break
                    # The top is stale: refresh it and, if stale too, the larger child (the
                    # likely next top) in one pass. Refreshing any element keeps every key an
                    # upper bound, so the first fresh top is still the exact argmax.
                    c = -1
                    if size > 2:
                        c = heap[1] if _above(heap[1], heap[2], key) else heap[2]
                    elif size == 2:
                        c = heap[1]
                    if (c >= 0 and stamp[c] != version
                            and taken[groups[c]] < capacity[groups[c]]):
                        gain[j], gain[c] = _gain_pair(j, c, e_start, e_count, e_tgt, coeffs,
                                                      weighted, unit, zero)
                        stamp[c] = version
                        key[c] = a * gain[c] - pen[c]
                        _sift_down(heap, size, 1 if heap[1] == c else 2, key)
                    else:
                        gain[j] = _gain(j, e_start, e_count, e_tgt, coeffs, weighted, unit,
                                        zero)
                    stamp[j] = version
                    key[j] = a * gain[j] - pen[j]
                    _sift_down(heap, size, 0, key)
                if size == 0:  # no candidate left, now or later
                    break
                j = heap[0]
                if not key[j] > 0:
                    if stop:
                        break
                    continue
                out[r, j] = 1
                chosen[picked] = j
                picked += 1
                taken[groups[j]] += 1
                size -= 1
                heap[0] = heap[size]
                _sift_down(heap, size, 0, key)
                begin = e_start[j]
                for q in range(begin, begin + e_count[j]):
                    u = e_tgt[q]
                    if unit:
                        miss[u] = 0
                    else:
                        miss[u] = miss[u] * keep[q]
                    weighted[u] = weights[u] * miss[u]
                version += 1
            # P back to 1 on the picks' targets only (the next row starts from the empty set)
            for c in range(picked):
                begin = e_start[chosen[c]]
                for q in range(begin, begin + e_count[chosen[c]]):
                    miss[e_tgt[q]] = 1
                    weighted[e_tgt[q]] = weights[e_tgt[q]]


def singleton_gains(tables: tuple[np.ndarray, ...], unit: bool) -> np.ndarray:
    """Every element's gain at the empty set from ``tables`` (``(e_start, e_count, e_tgt,
    coeffs, keep, weights)``, see :func:`greedy_rows`), summed as the kernel sums gains:
    the first step's gains of every row and call, computed once."""
    if numba is None:
        raise ValueError("compiled: numba is not installed (the compiled greedy needs it)")
    e_start, e_count, e_tgt, coeffs, _, weights = tables
    return _singletons(e_start, e_count, e_tgt, coeffs, weights, unit, weights.dtype.type(0))


def greedy_rows(tables: tuple[np.ndarray, ...], unit: bool, penalty: torch.Tensor,
                alphas: list[float], stop: bool, groups: np.ndarray | None,
                capacity: np.ndarray | None) -> torch.Tensor:
    """Greedy selections of every row of ``penalty`` (``(..., n)``, float32/64, CPU).

    ``tables``: ``(e_start, e_count, e_tgt, coeffs, keep, weights, singleton)``, the
    by-element CSR table (targets increasing within an element), its coefficients ``c``
    and ``1 - c``, the target weights and :func:`singleton_gains`, floating ones in
    ``penalty``'s dtype. Step ``i`` scores
    ``alphas[i] * f(j | S) - penalty_j`` (``len(alphas)`` steps) over the elements whose
    group has room (``groups``, ``capacity``; ``None``: no groups), takes the best if its
    score is positive and otherwise stops (``stop``) or skips the step. Distorted greedy's
    changing ``alphas`` are detected and re-key the heap each step. Returns 0/1 masks of
    ``penalty``'s shape and dtype.
    """
    if numba is None:
        raise ValueError("compiled: numba is not installed (the compiled greedy needs it)")
    dtype = penalty.dtype
    if dtype not in DTYPES or penalty.device.type != "cpu":
        raise ValueError(f"the compiled greedy runs float32/64 on CPU, got {dtype} on "
                         f"{penalty.device}")
    n = penalty.shape[-1]
    flat = penalty.detach().reshape(-1, n).contiguous().numpy()
    np_dtype = flat.dtype
    steps = np.asarray(alphas, dtype=np.float64).astype(np_dtype)
    rekey = bool(steps.size > 1 and np.any(steps != steps[0]))
    if groups is None or capacity is None:
        groups = np.zeros(n, np.int64)
        capacity = np.full(1, n, np.int64)
    out = np.zeros(flat.shape, np_dtype)
    e_start, e_count, e_tgt, coeffs, keep, weights, singleton = tables
    _greedy_kernel(e_start, e_count, e_tgt, coeffs, keep, weights, singleton, unit, flat,
                   steps, rekey,
                   stop, np.ascontiguousarray(groups, np.int64),
                   np.ascontiguousarray(capacity, np.int64), np_dtype.type(0), out)
    return torch.from_numpy(out).reshape(penalty.shape)
