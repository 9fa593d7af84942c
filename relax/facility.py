"""Facility location, with its multilinear extension in closed form by sorting.

``f(S) = sum_u max_{i in S} s_iu`` with ``s >= 0`` (0 for the empty set). Sort each
column ``u`` by decreasing similarity, ``s_(1)u >= s_(2)u >= ...``: the best selected
element is the ``r``-th exactly when it is selected and the ``r - 1`` better ones are not,

    F(x) = sum_u sum_r s_(r)u x_(r) E_r,     E_r = prod_{q < r} (1 - x_(q)),

and raising ``x_j`` (at rank ``t`` in column ``u``) to 1 removes every later term, so

    gains_j(x) = sum_u [ s_(t)u E_t (1 - x_(t)) - sum_{r > t} s_(r)u x_(r) E_r ].

Zero similarities never win and are dropped, so both cost O(nnz) after an
O(nnz log n) sort at construction.

Reference: Cornuejols, Fisher, Nemhauser, "Location of bank accounts", Management
Science 1977; the closed form follows Iyer, Bilmes et al., AISTATS 2014 style sorting.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from relax._kernels.segments import Segments, exclusive_cumprod, exclusive_cumsum
from relax.base import SetFunction
from relax.incidence import read_entries

__all__ = ["FacilityLocation"]


class FacilityLocation(SetFunction):
    """``f(S) = sum_u max_{i in S} s_iu``.

    Args:
        similarity: ``(n, m)`` non-negative finite similarities between element ``i``
            and customer/target ``u`` (dense or ``scipy.sparse``).
    """

    has_lp_relaxation = True

    def __init__(self, similarity: object) -> None:
        e, t, v, n, m = read_entries(similarity, "similarity", index_lists=False)
        if v.size and v.min() < 0:
            raise ValueError(f"similarity: must be non-negative, found {v.min():.6g}")
        super().__init__(n)
        self.m = m
        self._entries = (e, t, v)
        self._segments = Segments(e, t, v, n, m, order=v)

    @property
    def entries(self) -> int:
        """``n`` plus the similarities."""
        return self.n + self.nnz

    @property
    def nnz(self) -> int:
        """Number of non-zero similarities."""
        return self._segments.nnz

    def matrix(self) -> sp.csr_array:
        """The ``(n, m)`` similarity matrix as scipy CSR."""
        e, t, v = self._entries
        return sp.csr_array((v, (e, t)), shape=(self.n, self.m))

    def _sorted(self, x: torch.Tensor, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        bucket = self._segments.buckets[i]
        return self._cast(f"c{i}", bucket.coeffs, x), Segments.gather(x, bucket.elements)

    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(mask.shape[:-1], dtype=mask.dtype, device=mask.device)
        for i in range(len(self._segments.buckets)):
            s, xs = self._sorted(mask, i)
            total = total + (s * xs).amax(-1).sum(-1)
        return total

    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        for i in range(len(self._segments.buckets)):
            s, xs = self._sorted(x, i)
            total = total + (s * xs * exclusive_cumprod(1 - xs)).sum((-1, -2))
        return total

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        parts, tables = [], []
        for i, bucket in enumerate(self._segments.buckets):
            s, xs = self._sorted(x, i)
            before = exclusive_cumprod(1 - xs)
            later = exclusive_cumsum(s * xs * before, reverse=True)
            parts.append(s * before * (1 - xs) - later)
            tables.append(self._cast(f"e{i}", bucket.elements, x, floating=False))
        return self._segments.scatter(parts, tables, x)

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """The assignment LP ``max sum s_iu y_iu`` s.t. ``sum_i y_iu <= 1``, ``0 <= y_iu <= x_i``.

        One variable per non-zero similarity; exact at 0/1 points.
        """
        import cvxpy as cp

        e, t, v = self._entries
        nnz = len(v)
        if nnz == 0:
            return cp.Constant(0.0), []
        y = cp.Variable(nnz, name="assignment")
        pick = sp.csr_array((np.ones(nnz), (np.arange(nnz), e)), shape=(nnz, self.n))
        per_target = sp.csr_array((np.ones(nnz), (t, np.arange(nnz))), shape=(self.m, nnz))
        constraints = [y >= 0, y <= pick @ x, per_target @ y <= 1]
        return v @ y, constraints

    def __repr__(self) -> str:
        return f"FacilityLocation(n={self.n}, m={self.m}, nnz={self.nnz})"
