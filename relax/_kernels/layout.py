"""The CSR layout of a weighted coverage function, for row-by-row compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CoverageLayout"]


@dataclass(frozen=True)
class CoverageLayout:
    """Weighted coverage as CSR arrays over its ``m'`` covered targets.

    ``e_tgt[e_ptr[j]:e_ptr[j + 1]]`` are the targets of element ``j``,
    ``t_el[t_ptr[u]:t_ptr[u + 1]]`` the elements of target ``u``, ``weights`` the ``a_u``,
    ``singleton`` the gains at ``s = 0``.
    """

    e_ptr: np.ndarray  # (n + 1,) int64
    e_tgt: np.ndarray  # (nnz,) int64
    t_ptr: np.ndarray  # (m' + 1,) int64
    t_el: np.ndarray  # (nnz,) int64
    weights: np.ndarray  # (m',) float64
    singleton: np.ndarray  # (n,) float64
