"""Probabilistic-coverage gains of one batch row through sparse products, without trees.

With the factor ``F_e = 1 - p_e x_i`` of each entry ``e = (i, u)``, the miss probability
``P_u = prod_{e in u} F_e = exp(sum_{e in u} log F_e)`` and ``c_e = a_u p_e``:

    H_i = sum_{e in i} c_e P_u / F_e,          gains = (1 - x) H,
    vjp(v) = -v H - A_{c/F} (P S) + y A_{c p/F^2} P,    y = v (1 - x),   S = A^T_{p/F} y,

where ``A_w`` is the ``(n, m)`` incidence holding the values ``w`` (rows by element) and
``A^T_w`` its transpose (rows by target). This is the leave-one-out form of
:meth:`relax._target_products._TargetProducts._gains_vjp` (``D_lu = (P_u / F_lu) (S_u - y_l p_lu /
F_lu)``) with the products divided out. It is valid when no factor is 0, i.e. no entry
with ``p_e = 1`` (in the working dtype) meets ``x_i = 1``: the caller checks
(:meth:`RowProducts.has_zero_factor`) and keeps the division-free trees otherwise.
Dividing by ``F_e`` then loses nothing: every ``P_u`` with ``u in T_i`` carries ``F_e``,
and ``F_e >= 2^-24`` in float32.

A single row has one value per entry, so each sum is one CSR matrix-vector product whose
values are this call's ``log F``, ``c / F``... (the index arrays are built once). Rows of
a batch each need their own values: they are evaluated one after another, which beats the
trees' batched passes up to a number of rows that grows with ``nnz`` (the cut-off
``row_product_entries`` in :mod:`relax.tuning`).

Reference: the seed's multilinear extension; Calinescu, Chekuri, Pal, Vondrak, "Maximizing a
monotone submodular function subject to a matroid constraint", SIAM J. Comput. 2011.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import torch

__all__ = ["RowProducts"]


class _Layout:
    """One ordering of the entries as CSR index arrays, and for each entry the element
    whose ``x`` it reads (``gather``; by default the column indices themselves, as when
    rows are targets). int32 while the entries fit: the CSR kernels take them as they
    are, and ``index_select`` reads them as fast as int64."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, num_rows: int,
                 device: torch.device, gather: np.ndarray | None = None) -> None:
        index = np.int32 if cols.size < 2**31 - 1 else np.int64
        counts = np.bincount(rows, minlength=num_rows)
        crow = np.concatenate([[0], np.cumsum(counts)])
        self.crow = torch.from_numpy(crow.astype(index)).to(device)
        self.col = torch.from_numpy(cols.astype(index)).to(device)
        self.gather = (self.col if gather is None else
                       torch.from_numpy(gather.astype(index)).to(device))


class RowProducts:
    """The tables of one function for one device and dtype, and the closed forms above.

    Args:
        elements, targets, probs: the entries ``(i, u, p_iu)``; weights: ``(m,)`` ``a``.
        n, m: numbers of elements and targets; device, dtype: where the tables live.
    """

    def __init__(self, elements: np.ndarray, targets: np.ndarray, probs: np.ndarray,
                 weights: np.ndarray, n: int, m: int, device: torch.device,
                 dtype: torch.dtype) -> None:
        self.n, self.m = n, m
        by_target = np.lexsort((elements, targets))
        by_element = np.lexsort((targets, elements))
        # Rows by target gather x at each entry's element (their columns); rows by
        # element at their own.
        self._t = _Layout(targets[by_target], elements[by_target], m, device)
        self._e = _Layout(elements[by_element], targets[by_element], n, device,
                          gather=elements[by_element])
        p = torch.from_numpy(probs)
        a = torch.from_numpy(weights[targets])
        self._neg_p_t = (-p[by_target]).to(device=device, dtype=dtype)
        p_e = p[by_element].to(device=device, dtype=dtype)
        self._neg_p_e = -p_e
        self._c_e = (p * a)[by_element].to(device=device, dtype=dtype)
        # 1 / a_u per entry (0 where a_u = 0, whose c_e is 0 too): c p / F^2 = (c / F)^2 / a.
        self._inv_a_e = torch.where(a > 0, 1 / a, 0.0)[by_element].to(device=device,
                                                                        dtype=dtype)
        self._ones = torch.ones(n, dtype=dtype, device=device)
        self._one = torch.ones((), dtype=dtype, device=device)
        # Elements with an entry p = 1 in this dtype: only they can make a factor 0.
        unit = np.unique(elements[by_element][p_e.cpu().numpy() == 1])
        self._unit_elements = torch.from_numpy(unit.astype(np.int64)).to(device)

    def has_zero_factor(self, x: torch.Tensor) -> bool:
        """Whether some factor ``1 - p_e x_i`` is exactly 0 at some row of ``x``
        (``(..., n)``)."""
        if self._unit_elements.numel() == 0:
            return False
        return bool((x.index_select(-1, self._unit_elements) == 1).any())

    def _factors(self, layout: _Layout, neg_p: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``1 - p_e x_i`` in ``layout``'s entry order: a fresh buffer, one fused pass
        after the gather."""
        gathered = torch.index_select(x, 0, layout.gather)
        return torch.addcmul(self._one.expand_as(gathered), gathered, neg_p, out=gathered)

    def _ratio(self, x: torch.Tensor) -> torch.Tensor:
        """``c_e / F_e`` by element, divided in place in the factors' buffer."""
        factors = self._factors(self._e, self._neg_p_e, x)
        return torch.div(self._c_e, factors, out=factors)

    @staticmethod
    def _product(layout: _Layout, values: torch.Tensor, shape: tuple[int, int],
                 vector: torch.Tensor) -> torch.Tensor:
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            matrix = torch.sparse_csr_tensor(layout.crow, layout.col, values, shape,
                                             check_invariants=False)
        return torch.mv(matrix, vector)

    def gains_vjp(self, x: torch.Tensor
                  ) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        """``(gains, vjp)`` at one point ``x`` of shape ``(n,)``; no factor may be 0."""
        n, m = self.n, self.m
        log_miss = self._product(self._t, self._factors(self._t, self._neg_p_t, x).log_(),
                                 (m, n), self._ones)
        miss = log_miss.exp_()  # P_u (1 for targets nobody covers: never read)
        hidden = self._product(self._e, self._ratio(x), (n, m), miss)
        rest = torch.rsub(x, 1)
        gains = rest * hidden

        def vjp(v: torch.Tensor) -> torch.Tensor:
            v = v.to(x.dtype)
            y = v * rest
            # The factors are recomputed (two gathers) rather than kept for every step.
            factors_t = self._factors(self._t, self._neg_p_t, x)
            neg_spread = self._product(  # -S = A^T_{-p/F} y
                self._t, torch.div(self._neg_p_t, factors_t, out=factors_t), (m, n), y)
            ratio = self._ratio(x)  # c / F
            neg_outer = self._product(self._e, ratio, (n, m), miss * neg_spread)
            inner = self._product(self._e, ratio.square_().mul_(self._inv_a_e), (n, m), miss)
            return torch.addcmul(neg_outer.addcmul_(v, hidden, value=-1), y, inner)

        return gains, vjp
