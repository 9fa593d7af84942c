"""The CSR layout of a weighted coverage function, for row-by-row compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CoverageLayout", "index_array"]


@dataclass(frozen=True)
class CoverageLayout:
    """Weighted coverage as CSR arrays over its ``m'`` covered targets.

    ``e_tgt[e_ptr[j]:e_ptr[j + 1]]`` are the targets of element ``j``,
    ``t_el[t_ptr[u]:t_ptr[u + 1]]`` the elements of target ``u``, ``weights`` the ``a_u``,
    ``singleton`` the gains at ``s = 0``, ``reach[j]`` the entries of ``t_el`` over
    ``j``'s targets (``sum_{u in T_j} |E_u|``: what a change of ``j``'s factor makes stale).

    Every index array is unsigned: the row pointers uint64, the per-entry indices the
    narrower of uint32 and uint64 that holds them (:func:`index_array`). numba wraps
    negative indices, so each signed index a kernel reads from memory costs a compare and
    a select before its load; and the per-entry arrays are streamed once per pass, so their
    width is memory traffic (a gather pass over 10^6 entries: int64 1.42 SpMV, uint64 0.68;
    a scatter over 7% of them 35% faster in uint32 than in uint64).
    """

    e_ptr: np.ndarray  # (n + 1,) uint64
    e_tgt: np.ndarray  # (nnz,) uint32 (uint64 past 2^32 targets)
    t_ptr: np.ndarray  # (m' + 1,) uint64
    t_el: np.ndarray  # (nnz,) uint32 (uint64 past 2^32 elements)
    weights: np.ndarray  # (m',) float64
    singleton: np.ndarray  # (n,) float64
    reach: np.ndarray  # (n,) int64


def index_array(values: np.ndarray, bound: int) -> np.ndarray:
    """``values`` (all in ``[0, bound)``) as a contiguous uint32 array, or uint64 when
    ``bound`` exceeds uint32."""
    dtype = np.uint32 if bound <= np.iinfo(np.uint32).max else np.uint64
    return np.ascontiguousarray(values, dtype)
