"""Greedy gains of (probabilistic) coverage: updated incrementally (a step touches only the
chosen element's neighbourhood) or re-evaluated, both with canonical sums for near ties
(the states behind ``greedy_state`` of the coverage functions)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from relax._kernels.segments import expand_ranges, segment_reduce
from relax.base import GreedyState

__all__ = ["CoverageGreedyState", "ReevaluatedCoverageState"]


class CoverageGreedyState(GreedyState):
    """Greedy gains of (probabilistic) coverage, updated where they change.

    At a 0/1 set ``S`` the miss probabilities are ``P_u = prod_{i in S} (1 - c_iu)`` and
    ``f(j | S) = sum_u a_u c_ju P_u`` for ``j not in S``. Adding ``e`` multiplies ``P_u`` by
    ``1 - c_eu`` on the targets of ``e`` only, so only the elements sharing a target with
    ``e`` change: ``f(j | S + e) = f(j | S) - sum_{u in T_e} a_u c_ju (P_u - P_u')``. An
    addition costs ``O(sum_{u in T_e} deg(u))`` per row instead of ``O(nnz)``.

    A per-element count of targets still missed (``P_u > 0``) sets the gain of an element
    whose targets are all covered to exactly 0, as a full evaluation gives. Otherwise the
    updated gains agree with ``gains(mask)`` to rounding (sums of the same terms in
    another order), within :meth:`tolerance`; with integer weights and unit coefficients
    (plain coverage) the updates are exact (``exact``). The greedy solvers settle scores
    within the tolerance of the best one with :meth:`gains_exact_at`, which sums each
    element's remaining terms afresh, so elements whose remaining contributions are the
    same tie exactly, as they do in a full evaluation.
    """

    def __init__(self, f: Any, like: torch.Tensor) -> None:
        self.f = f
        n = f.n
        self._shape = like.shape
        self._rows = rows = math.prod(like.shape[:-1])
        dtype, device = like.dtype, like.device
        self._mask = torch.zeros((rows, n), dtype=dtype, device=device)
        self._miss = torch.ones((rows, f.m), dtype=dtype, device=device)
        self._by_e, self._by_t = f._compressed(like)
        self._weights = f._cast("a", f.weights, like)
        self._gains = f._singleton_gains(like).expand(rows, n).clone()
        self._alive = self._by_e.count.expand(rows, n).clone()  # targets with P_u > 0
        self._unit = f._unit_coeffs
        self.mask = self._mask.view(self._shape)
        self._steps = 0
        singles = f._lazy["singles"]
        self._scale = float(singles.max()) if singles.numel() else 0.0
        self.exact = _exact_integer_sums(f, dtype)
        self._eps = torch.finfo(dtype).eps

    def tolerance(self) -> float:
        """Rounding bound of the updated gains: one rounding per update and per term."""
        if self.exact:
            return 0.0
        return 8.0 * (self._steps + 2) * self._eps * self._scale

    @property
    def _sets(self) -> torch.Tensor:
        return self._mask

    def gains_exact_at(self, index: torch.Tensor) -> torch.Tensor:
        """Each element's remaining terms ``a_u c_ju P_u`` (zeros dropped), summed afresh."""
        return _remaining_sums(self, index)

    @property
    def gains(self) -> torch.Tensor:
        """``(..., n)`` marginal gains of the current sets (kept up to date in place)."""
        # A chosen element, or one with no target left, has gain exactly 0, as a full
        # evaluation gives (not the rounding residue of the subtractions).
        return torch.where(self._alive > 0, self._gains, 0).view(self._shape)

    def add(self, index: torch.Tensor, take: torch.Tensor) -> None:
        """Add ``index[r]`` to the rows ``r`` that take it, updating the gains in place."""
        n, m = self.f.n, self.f.m
        by_e, by_t = self._by_e, self._by_t
        self._steps += 1
        if self._rows == 1 and index.device.type == "cpu":
            # One row (the common large-instance case): plain slices, no range expansion.
            if not bool(take.reshape(-1)[0]):
                return
            elem = int(index.reshape(-1)[0])
            self._mask[0, elem] = 1
            first, count = int(by_e.start[elem]), int(by_e.count[elem])
            target = by_e.index[first:first + count]
            coeffs = by_e.coeffs[first:first + count]
            row1 = None
            cell = target
        else:
            rows = torch.nonzero(take.reshape(-1)).squeeze(1)
            if rows.numel() == 0:
                return
            elems = index.reshape(-1)[rows]
            self._mask[rows, elems] = 1  # the rows that take point outside their sets
            pos1, own1 = expand_ranges(by_e.start[elems], by_e.count[elems])
            row1 = rows[own1]
            target = by_e.index[pos1]
            coeffs = by_e.coeffs[pos1]
            cell = row1 * m + target
        miss = self._miss.view(-1)
        old = miss[cell]
        live = torch.nonzero(old).squeeze(1)  # targets already missed by nobody drop out
        target, cell, old = target[live], cell[live], old[live]
        if row1 is not None:
            row1 = row1[live]
        if self._unit:
            miss[cell] = 0
            drop = self._weights[target] * old
            died = None
        else:
            new = old * torch.rsub(coeffs[live], 1)
            miss[cell] = new
            drop = self._weights[target] * (old - new)
            died = (new == 0).to(self._alive.dtype)
        pos2, own2 = expand_ranges(by_t.start[target], by_t.count[target])
        slot = by_t.index[pos2]
        if row1 is not None:
            slot = row1[own2] * n + slot
        delta = drop[own2] if self._unit else drop[own2] * by_t.coeffs[pos2]
        self._gains.view(-1).index_add_(0, slot, delta, alpha=-1)
        dead = torch.ones_like(slot) if died is None else died[own2]
        self._alive.view(-1).index_add_(0, slot, dead, alpha=-1)
        # A chosen element has gain 0 from now on: its count drops out of the positives.
        if row1 is None:
            self._alive[0, elem] = 0
        else:
            self._alive[rows, elems] = 0


def _remaining_sums(state: Any, index: torch.Tensor) -> torch.Tensor:
    """``f(j | S)`` at ``index`` from the state's miss probabilities ``_miss``: each
    element's nonzero terms ``a_u c_ju P_u`` in target order, one segment sum per element,
    so elements whose remaining terms are equal term by term get equal sums whatever their
    targets' positions (a CSR product's vectorized sums depend on them)."""
    f = state.f
    n, m = f.n, f.m
    shape = index.shape
    width = shape[-1]
    flat = index.reshape(state._rows, width).reshape(-1)
    rows = torch.arange(state._rows, device=index.device).repeat_interleave(width)
    by_e = state._by_e
    pos, own = expand_ranges(by_e.start[flat], by_e.count[flat])
    target = by_e.index[pos]
    terms = state._weights[target] * state._miss.view(-1)[rows[own] * m + target]
    if not state._unit:
        terms = terms * by_e.coeffs[pos]
    keep = torch.nonzero(terms).squeeze(1)  # identical remaining terms, identical sums
    lengths = torch.bincount(own[keep], minlength=flat.numel())
    out = segment_reduce(terms[keep], "sum", lengths)
    chosen = state._sets.view(-1)[rows * n + flat] != 0
    return torch.where(chosen, torch.zeros_like(out), out).reshape(shape)


def _exact_integer_sums(f: Any, dtype: torch.dtype) -> bool:
    """Plain coverage with integer weights whose total fits the mantissa: every gain, full
    or updated, is an exact integer sum, so no tie needs settling."""
    weights = f.weights.numpy()
    return bool(f._unit_coeffs and np.all(weights == np.round(weights))
                and float(weights.sum()) * torch.finfo(dtype).eps < 1)


class ReevaluatedCoverageState(GreedyState):
    """Greedy gains of (probabilistic) coverage re-evaluated by ``f.gains`` after each
    addition (small functions, where the incremental bookkeeping costs more).

    A full evaluation sums each element's terms in its kernel's order (a CSR product's
    vectorized partial sums depend on where the terms sit), so two elements with equal
    remaining contributions can differ by rounding. Unless the sums are exact integers,
    the state is therefore ``exact = False`` with the rounding bound of one full
    evaluation, and keeps the miss probabilities ``P_u`` so that :meth:`gains_exact_at`
    settles near ties from canonical sums, as :class:`CoverageGreedyState` does.
    """

    def __init__(self, f: Any, like: torch.Tensor) -> None:
        super().__init__(f, like)
        self._rows = rows = math.prod(like.shape[:-1])
        self.exact = _exact_integer_sums(f, like.dtype)
        self._tolerance = 0.0
        if self.exact:  # nothing to settle: no bookkeeping
            return
        self._unit = f._unit_coeffs
        self._by_e, by_t = f._compressed(like)
        self._miss = torch.ones((rows, f.m), dtype=like.dtype, device=like.device)
        self._weights = f._cast("a", f.weights, like)
        singles = f._singleton_gains(like)
        scale = float(singles.max()) if singles.numel() else 0.0
        # One rounding per factor of a target's product and per term of an element's sum.
        depth = int(self._by_e.count.max()) + int(by_t.count.max()) if f.nnz else 0
        self._tolerance = 8.0 * (depth + 2) * torch.finfo(like.dtype).eps * scale

    @property
    def _sets(self) -> torch.Tensor:
        return self.mask.reshape(self._rows, self.f.n)

    def tolerance(self) -> float:
        return self._tolerance

    def gains_exact_at(self, index: torch.Tensor) -> torch.Tensor:
        """Each element's remaining terms ``a_u c_ju P_u`` (zeros dropped), summed afresh."""
        return _remaining_sums(self, index)

    def add(self, index: torch.Tensor, take: torch.Tensor) -> None:
        super().add(index, take)
        if self.exact:
            return
        rows = torch.nonzero(take.reshape(-1)).squeeze(1)
        if rows.numel() == 0:
            return
        elems = index.reshape(-1)[rows]
        by_e = self._by_e
        pos, own = expand_ranges(by_e.start[elems], by_e.count[elems])
        cell = rows[own] * self.f.m + by_e.index[pos]
        miss = self._miss.view(-1)
        if self._unit:
            miss[cell] = 0
        else:
            miss[cell] = miss[cell] * torch.rsub(by_e.coeffs[pos].to(miss.dtype), 1)
