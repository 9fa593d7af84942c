"""Weighted and probabilistic coverage, with closed-form multilinear extensions.

Weighted coverage: element ``i`` covers the targets ``T_i``; ``f(S) = sum_u a_u [u covered]``.
With ``P_u(x) = prod_{i covers u} (1 - x_i)`` (the probability that nobody covers u),

    F(x) = sum_u a_u (1 - P_u(x)),        gains_j(x) = sum_{u in T_j} a_u P_u(x).

Probabilistic coverage: element ``i`` detects target ``u`` with probability ``p_iu``;
``f(S) = sum_u a_u (1 - prod_{i in S} (1 - p_iu))``, and with ``P_u = prod_i (1 - p_iu x_i)``

    F(x) = sum_u a_u (1 - P_u(x)),
    gains_j(x) = (1 - x_j) sum_u a_u p_ju prod_{i != j} (1 - p_iu x_i),

the leave-one-out product taken as exclusive prefix times suffix products, never by
division, so ``x_i = 1`` and ``p = 1`` stay finite. Both cost O(nnz) per evaluation.

Fast paths, all giving the same values as the formulas above (to rounding):

* evaluations run batch-last (``x^T``, rows of the batch contiguous) through padded
  per-target tables and a sparse ``(n, m')`` product, never a dense ``(batch, n, m)``;
* ``gains_at`` reads only the targets of the requested elements and their entries;
* ``gains_vjp`` differentiates ``gains`` in closed form (no autograd graph), for D-CSG;
* ``greedy_state`` updates the discrete gains of growing sets where they change
  (:class:`CoverageGreedyState`), so a greedy step costs the chosen element's
  neighbourhood instead of ``O(nnz)``.

Reference: Krause and Golovin, "Submodular Function Maximization", 2014 (coverage);
El-Arini et al., KDD 2009 (probabilistic coverage).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from relax.base import GreedyState, SetFunction
from relax.incidence import read_entries, read_weights
from relax.segments import Segments, expand_ranges, gather_rows

__all__ = ["CoverageGreedyState", "ProbabilisticCoverage", "WeightedCoverage"]

# log(1 - p) is -inf at p = 1; the exponential-cone relaxation uses this floor instead,
# which changes f at 0/1 points by at most a_u * 1e-12 per target.
_LOG_MISS_FLOOR = math.log(1e-12)


def _leave_one_out(factors: torch.Tensor) -> torch.Tensor:
    """``prod_{l' != l} factors[:, l', :]`` for every ``l`` along dim 1, division-free.

    Exclusive prefix times exclusive suffix products; the suffix is a prefix product of
    the reversed rows (an ``index_select``: ``flip`` is several times slower on CPU).
    """
    width = factors.shape[1]
    if width == 1:
        return torch.ones_like(factors)
    ones = torch.ones_like(factors[:, :1])
    before = torch.cat([ones, factors[:, :-1]], 1).cumprod(1)
    rev = torch.arange(width - 1, -1, -1, device=factors.device)
    reversed_ = factors.index_select(1, rev)
    after = torch.cat([ones, reversed_[:, :-1]], 1).cumprod(1).index_select(1, rev)
    return before * after


class _TargetProducts(SetFunction):
    """Shared machinery: ``F = sum_u a_u (1 - prod_i (1 - c_iu x_i))`` over sparse entries.

    Evaluations work batch-last: a batch ``(..., n)`` becomes ``x^T`` of shape ``(n + 1, B)``
    (a zero row for the padding slot), each bucket gathers whole rows of it, so every
    kernel is contiguous in the batch and the per-target results ``(m', B)`` (the ``m'``
    targets some element touches) meet the ``(n, m')`` incidence in one sparse product.

    ``incremental_threshold``: ``greedy_state`` updates gains incrementally from this many
    (batch rows x padded entries) on; below it, re-evaluating is cheaper than the update's
    bookkeeping (a per-instance attribute may override it).
    """

    # Coefficients are all 1 (weighted coverage): the factors skip a multiplication.
    _unit_coeffs = False
    incremental_threshold = 1 << 14

    def __init__(self, elements: np.ndarray, targets: np.ndarray, coeffs: np.ndarray,
                 n: int, m: int, weights: np.ndarray) -> None:
        super().__init__(n)
        self.m = m
        self._entries = (elements, targets, coeffs)
        self._segments = Segments(elements, targets, coeffs, n, m)
        self._weights = torch.from_numpy(weights)
        self._lazy: dict[str, torch.Tensor] = {}

    @property
    def nnz(self) -> int:
        """Number of non-zero (element, target) incidences."""
        return self._segments.nnz

    @property
    def weights(self) -> torch.Tensor:
        """Target weights ``a`` (float64, CPU)."""
        return self._weights

    def matrix(self) -> sp.csr_array:
        """The ``(n, m)`` incidence/probability matrix as scipy CSR."""
        e, t, c = self._entries
        return sp.csr_array((c, (e, t)), shape=(self.n, self.m))

    # ------------------------------------------------------------------ kernels
    def _transposed(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., n) -> (n + 1, B)``: batch-last, with a zero row for the padding slot."""
        flat = x.reshape(math.prod(x.shape[:-1]), self._n)
        pad = torch.zeros((1, flat.shape[0]), dtype=x.dtype, device=x.device)
        return torch.cat([flat.T, pad], 0)

    def _buckets(self, xt: torch.Tensor) -> list[tuple[str, Any]]:
        """``[(cache key, bucket)]`` of the tables suited to ``xt``'s batch size."""
        tag, buckets = self._segments.buckets_for(xt.shape[1])
        return [(f"{tag}{i}", bucket) for i, bucket in enumerate(buckets)]

    def _bucket_factors(self, xt: torch.Tensor, key: str, bucket: Any) -> torch.Tensor:
        """``1 - c_iu x_i`` for one bucket: ``(m_b, L, B)``."""
        table = self._cast("e" + key, bucket.elements, xt, floating=False)
        gathered = gather_rows(xt, table.reshape(-1)).reshape(table.shape + (xt.shape[1],))
        # torch.rsub(t, 1) is 1 - t without the Python-level operator wrapper (hot path).
        if self._unit_coeffs:
            return torch.rsub(gathered, 1)
        coeffs = self._cast("c" + key, bucket.coeffs, xt)
        return torch.rsub(coeffs.unsqueeze(-1) * gathered, 1)

    def _bucket_targets(self, xt: torch.Tensor, key: str, bucket: Any) -> torch.Tensor:
        """The bucket's targets as positions among the covered targets (cached)."""
        cache_key = ("p" + key, xt.device, torch.int64)
        found = self._cast_cache.get(cache_key)
        if found is None:
            found = self._segments.positions(bucket.targets).to(xt.device)
            self._cast_cache[cache_key] = found
        return found

    def _covered_weights(self, like: torch.Tensor) -> torch.Tensor:
        """Weights of the covered targets: ``(m',)``."""
        if "covered_weights" not in self._lazy:
            self._lazy["covered_weights"] = self._weights[self._segments.covered]
        return self._cast("a'", self._lazy["covered_weights"], like)

    def _per_target(self, xt: torch.Tensor, parts: list[tuple[str, Any, torch.Tensor]],
                    fill: float) -> torch.Tensor:
        """Per-bucket ``(m_b, B)`` results placed by covered target: ``(m', B)``."""
        covered = len(self._segments.covered)
        if len(parts) == 1 and parts[0][1].targets.numel() == covered:
            return parts[0][2]  # one bucket holding every covered target, in order
        out = torch.full((covered, xt.shape[1]), fill, dtype=parts[0][2].dtype if parts else
                         xt.dtype, device=xt.device)
        for key, bucket, part in parts:
            # In place on a fresh tensor (autograd records it): no copy of the whole block.
            out.index_copy_(0, self._bucket_targets(xt, key, bucket), part)
        return out

    def _miss(self, xt: torch.Tensor) -> torch.Tensor:
        """``P_u = prod_i (1 - c_iu x_i)`` for the covered targets: ``(m', B)``."""
        parts = []
        for key, bucket in self._buckets(xt):
            factors = self._bucket_factors(xt, key, bucket)
            parts.append((key, bucket,
                          factors[:, 0] if factors.shape[1] == 1 else factors.prod(1)))
        return self._per_target(xt, parts, 1.0)

    def _untransposed(self, t: torch.Tensor, shape: torch.Size) -> torch.Tensor:
        """``(n, B) -> shape``, the inverse of :meth:`_transposed` (without the pad row)."""
        return t.T.reshape(shape)

    def _multilinear(self, x: torch.Tensor) -> torch.Tensor:
        miss = self._miss(self._transposed(x))
        total = self._covered_weights(x).unsqueeze(0) @ torch.rsub(miss, 1)  # (1, B)
        return total.reshape(x.shape[:-1])

    def _value(self, mask: torch.Tensor) -> torch.Tensor:
        # On 0/1 points every factor product is exact, so F(mask) is f(mask).
        return self._multilinear(mask)

    def _gains_at(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        # Local formula: only the targets of the requested elements, and only their
        # entries, are read -- O(sum of deg(j) * deg(u)) instead of O(nnz) per row.
        if index.shape[:-1] != x.shape[:-1]:
            return super()._gains_at(x, index)
        n = self._n
        flat_x = x.reshape(-1)
        rows = math.prod(x.shape[:-1])
        width = index.shape[-1]
        elem = index.reshape(-1)
        row = torch.arange(rows, device=x.device).repeat_interleave(width)
        by_e, by_t = self._compressed(x)
        pos1, own1 = _expand(by_e.start[elem], by_e.count[elem])
        target = by_e.index[pos1]
        row1 = row[own1]
        pos2, own2 = _expand(by_t.start[target], by_t.count[target])
        other = by_t.index[pos2]
        xs = flat_x[row1[own2] * n + other]
        if self._unit_coeffs:
            factors = 1 - xs
        else:
            factors = 1 - by_t.coeffs[pos2] * xs
            # Leave the element itself out of its own product (the (1 - x_j) goes outside).
            factors = torch.where(other == elem[own1][own2], torch.ones_like(factors), factors)
        prods = _segment(factors, "prod", by_t.count[target])
        contrib = self._cast("a", self._weights, x)[target] * prods
        if not self._unit_coeffs:
            contrib = contrib * by_e.coeffs[pos1]
        out = _segment(contrib, "sum", by_e.count[elem])
        if not self._unit_coeffs:
            out = out * (1 - flat_x[row * n + elem])
        return out.reshape(index.shape)

    def _compressed(self, like: torch.Tensor) -> tuple[Any, Any]:
        """The by-element and by-target tables on ``like``'s device (coefficients in its
        dtype), cached."""
        key = ("compressed", like.device, like.dtype)
        cached = self._cast_cache.get(key)
        if cached is None:
            seg = self._segments
            cached = tuple(
                type(c)(start=c.start.to(like.device), count=c.count.to(like.device),
                        index=c.index.to(like.device),
                        coeffs=c.coeffs.to(device=like.device, dtype=like.dtype))
                for c in (seg.by_element(), seg.by_target()))
            self._cast_cache[key] = cached
        return cached

    def _singleton_gains(self, like: torch.Tensor) -> torch.Tensor:
        """``f({j}) = sum_u a_u c_ju``, ``(n,)`` in ``like``'s dtype (from float64, cached)."""
        if "singles" not in self._lazy:
            e, t, c = self._entries
            self._lazy["singles"] = torch.from_numpy(
                np.bincount(e, weights=self._weights.numpy()[t] * c, minlength=self._n))
        return self._cast("singles", self._lazy["singles"], like)

    def greedy_state(self, like: torch.Tensor) -> GreedyState:
        """Incremental marginal gains for large batches (see :class:`CoverageGreedyState`)."""
        rows = math.prod(like.shape[:-1])
        if rows * self._segments.padded_size() >= self.incremental_threshold:
            return CoverageGreedyState(self, like)
        return GreedyState(self, like)


def _exclusive_sum(t: torch.Tensor) -> torch.Tensor:
    """``sum_{l' != l} t[:, l', :]`` along dim 1 (a power of two), with no subtraction.

    Pairwise: at each level every block gets the sum of its sibling block added, so each
    entry ends with the sum of all the others, ``log2(L)`` passes instead of prefix and
    suffix scans (and never a total minus the own term, which could cancel).
    """
    rows, width, batch = t.shape
    if width == 1:
        return torch.zeros_like(t)
    if width == 4:  # the common small case, written out
        t0, t1, t2, t3 = t.unbind(1)
        first, second = t0 + t1, t2 + t3
        return torch.stack([t1 + second, t0 + second, t3 + first, t2 + first], 1)
    swap = torch.tensor([1, 0], device=t.device)
    pairs = t.reshape(rows, width // 2, 2, batch)
    out = pairs.index_select(2, swap).reshape(rows, width, batch)  # level 1: the sibling
    sums = pairs.sum(2)
    block = 2
    while block < width:
        pairs = sums.reshape(rows, width // (2 * block), 2, batch)
        out.view(rows, width // (2 * block), 2, block, batch).add_(
            pairs.index_select(2, swap).unsqueeze(3))
        sums = pairs.sum(2)
        block *= 2
    return out


def _has_zero(factors: torch.Tensor) -> bool:
    """Whether any factor ``1 - c x`` is <= 0 (one pass and one sync; usually False)."""
    return factors.numel() > 0 and bool(factors.amin() <= 0)


def _segment(data: torch.Tensor, reduce: str, lengths: torch.Tensor) -> torch.Tensor:
    """``segment_reduce`` over consecutive groups, also when there is no data at all."""
    if data.numel() == 0:
        fill = 1.0 if reduce == "prod" else 0.0
        # Keep the graph: an empty reduction of ``data`` plus the identity.
        return data.sum() * 0 + torch.full(lengths.shape, fill, dtype=data.dtype,
                                           device=data.device)
    return torch.segment_reduce(data, reduce, lengths=lengths)


def _expand(start: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return expand_ranges(start, count)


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

    def __init__(self, f: _TargetProducts, like: torch.Tensor) -> None:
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
        mantissa = torch.finfo(dtype).eps
        weights = f.weights.numpy()
        # Plain coverage with integer weights: every update is an exact integer sum.
        self.exact = bool(self._unit and np.all(weights == np.round(weights))
                          and float(weights.sum()) * mantissa < 1)
        self._eps = mantissa

    def tolerance(self) -> float:
        """Rounding bound of the updated gains: one rounding per update and per term."""
        if self.exact:
            return 0.0
        return 8.0 * (self._steps + 2) * self._eps * self._scale

    def gains_exact_at(self, index: torch.Tensor) -> torch.Tensor:
        """Each element's remaining terms ``a_u c_ju P_u`` (zeros dropped), summed afresh."""
        n, m = self.f.n, self.f.m
        shape = index.shape
        width = shape[-1]
        flat = index.reshape(self._rows, width).reshape(-1)
        rows = torch.arange(self._rows, device=index.device).repeat_interleave(width)
        by_e = self._by_e
        pos, own = _expand(by_e.start[flat], by_e.count[flat])
        target = by_e.index[pos]
        terms = self._weights[target] * self._miss.view(-1)[rows[own] * m + target]
        if not self._unit:
            terms = terms * by_e.coeffs[pos]
        keep = torch.nonzero(terms).squeeze(1)  # identical remaining terms, identical sums
        lengths = torch.bincount(own[keep], minlength=flat.numel())
        out = _segment(terms[keep], "sum", lengths)
        chosen = self._mask.view(-1)[rows * n + flat] != 0
        return torch.where(chosen, torch.zeros_like(out), out).reshape(shape)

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
            pos1, own1 = _expand(by_e.start[elems], by_e.count[elems])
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
        pos2, own2 = _expand(by_t.start[target], by_t.count[target])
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


class WeightedCoverage(_TargetProducts):
    """``f(S) = sum_u a_u [some i in S covers u]``.

    Args:
        incidence: ``(n, m)`` 0/1 matrix (dense, ``scipy.sparse``) or index lists
            (``incidence[i]`` = targets covered by element ``i``).
        weights: ``(m,)`` non-negative target weights ``a`` (default all ones).
        num_targets: ``m`` when ``incidence`` is index lists and trailing targets are
            covered by nobody.
    """

    has_lp_relaxation = True
    has_closed_form_vjp = True
    _unit_coeffs = True

    def __init__(self, incidence: object, weights: object = None,
                 num_targets: int | None = None) -> None:
        e, t, v, n, m = read_entries(incidence, "incidence", num_targets)
        if not np.all(v == 1):
            raise ValueError("incidence: expected 0/1 entries (element i covers target u); "
                             "use ProbabilisticCoverage for detection probabilities")
        super().__init__(e, t, v, n, m, read_weights(weights, m))

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        xt = self._transposed(x)
        weighted = self._covered_weights(x).unsqueeze(-1) * self._miss(xt)  # a_u P_u
        return self._untransposed(self._incidence().matmul(weighted), x.shape)

    def _incidence(self) -> Any:
        return self._segments.incidence(coeffs=False)

    def _gains_vjp(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Closed-form derivative: with ``V = A^T v`` and ``dP_u = a_u V_u``,

            d gains / dx_i (v) = -sum_{u in T_i} dP_u prod_{l != i, l covers u} (1 - x_l)
                               = -(A (dP * P))_i / (1 - x_i)      for x_i < 1,

        two sparse products and no per-entry work. At ``x_i = 1`` the leave-one-out product
        is the product of the other factors, non-zero only where ``i`` is the target's one
        zero factor: ``-(A (dP * Pnz * [zeros_u = 1]))_i``. Dividing by ``1 - x_i`` loses no
        accuracy: every ``P_u`` with ``u in T_i`` carries the factor ``1 - x_i``.
        """
        xt = self._transposed(x)
        weights = self._covered_weights(x).unsqueeze(-1)
        buckets = self._buckets(xt)
        factors = [(key, bucket, self._bucket_factors(xt, key, bucket))
                   for key, bucket in buckets]
        miss = self._per_target(xt, [(k, b, t.prod(1)) for k, b, t in factors], 1.0)
        incidence = self._incidence()
        gains = self._untransposed(incidence.apply(weights * miss), x.shape)
        alone = None
        if any(_has_zero(t) for _, _, t in factors):
            zero = [(k, b, t == 0) for k, b, t in factors]
            count = self._per_target(xt, [(k, b, z.sum(1)) for k, b, z in zero], 0)
            nonzero = self._per_target(
                xt, [(k, b, torch.where(z, torch.ones_like(t), t).prod(1))
                     for (k, b, z), (_, _, t) in zip(zero, factors, strict=True)], 1.0)
            alone = nonzero * (count == 1)
            del zero
        del factors
        rest = torch.rsub(xt[:-1], 1)  # (n, B)
        rows = xt.shape[1]

        def vjp(v: torch.Tensor) -> torch.Tensor:
            vt = v.to(x.dtype).reshape(rows, self._n).T
            dmiss = weights * incidence.transposed.apply(vt)  # dP_u
            spread = incidence.apply(dmiss * miss)
            if alone is None:
                return self._untransposed(-spread / rest, x.shape)
            at_one = rest == 0
            grad = torch.where(at_one, -incidence.apply(dmiss * alone),
                               -spread / torch.where(at_one, torch.ones_like(rest), rest))
            return self._untransposed(grad, x.shape)

        return gains, vjp

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u min(1, sum_i A_iu x_i)``: concave, exact at 0/1 points."""
        import cvxpy as cp

        return self._weights.numpy() @ cp.minimum(1, self.matrix().T @ x), []

    def __repr__(self) -> str:
        return f"WeightedCoverage(n={self.n}, m={self.m}, nnz={self.nnz})"


class ProbabilisticCoverage(_TargetProducts):
    """``f(S) = sum_u a_u (1 - prod_{i in S} (1 - p_iu))``: expected weight detected.

    Args:
        probs: ``(n, m)`` detection probabilities in [0, 1] (dense or ``scipy.sparse``).
        weights: ``(m,)`` non-negative target weights (default all ones).

    ``p = 1`` is exact everywhere in ``value``, ``multilinear`` and ``gains``. In
    ``concave_relaxation`` the miss log-probability ``log(1 - p)`` is floored at
    ``log(1e-12)`` (``-inf`` has no conic form), so there ``f`` at 0/1 points is off by at
    most ``1e-12 * a_u`` per target.
    """

    has_lp_relaxation = True
    has_concave_relaxation = True
    has_closed_form_vjp = True

    def __init__(self, probs: object, weights: object = None) -> None:
        e, t, v, n, m = read_entries(probs, "probs", index_lists=False)
        if v.size and (v.min() < 0 or v.max() > 1):
            raise ValueError(f"probs: probabilities must lie in [0, 1], got min {v.min():.6g} "
                             f"and max {v.max():.6g}")
        super().__init__(e, t, v, n, m, read_weights(weights, m))

    def _gains(self, x: torch.Tensor) -> torch.Tensor:
        xt = self._transposed(x)
        out = xt.new_zeros(xt.shape)
        for key, bucket in self._buckets(xt):
            others = _leave_one_out(self._bucket_factors(xt, key, bucket))  # prod_{i != j}
            part = others * self._bucket_scale(xt, key, bucket).unsqueeze(-1)
            table = self._cast("e" + key, bucket.elements, x, floating=False)
            out = out.index_add(0, table.reshape(-1), part.reshape(table.numel(), xt.shape[1]))
        return self._untransposed(torch.rsub(xt[:-1], 1) * out[:-1], x.shape)

    def _bucket_scale(self, xt: torch.Tensor, key: str, bucket: Any) -> torch.Tensor:
        """``a_u p_ju`` per entry of one bucket: ``(m_b, L)`` (cached)."""
        cache_key = ("scale" + key, xt.device, xt.dtype)
        scale = self._cast_cache.get(cache_key)
        if scale is None:
            weights = self._weights[bucket.targets].unsqueeze(-1)
            scale = (bucket.coeffs * weights).to(device=xt.device, dtype=xt.dtype)
            self._cast_cache[cache_key] = scale
        return scale

    def _constant_part(self, xt: torch.Tensor, key: str, bucket: Any) -> torch.Tensor:
        """``sum_u a_u p_ju`` over a width-1 bucket, per element: ``(n + 1, 1)`` (cached)."""
        cache_key = ("constant" + key, xt.device, xt.dtype)
        part = self._cast_cache.get(cache_key)
        if part is None:
            scale = self._bucket_scale(xt, key, bucket)
            table = self._cast("e" + key, bucket.elements, xt, floating=False).reshape(-1)
            part = xt.new_zeros((self._n + 1, 1)).index_add_(0, table, scale.reshape(-1, 1))
            self._cast_cache[cache_key] = part
        return part

    def _gains_vjp(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Closed-form derivative. With ``F_iu = 1 - p_iu x_i``, ``H_j = sum_u a_u p_ju
        prod_{i != j} F_iu`` (so ``gains = (1 - x) H``) and ``y = v (1 - x)``,

            vjp(v)_l = -v_l H_l - sum_u a_u p_lu D_lu,
            D_lu = sum_{j != l} y_j p_ju prod_{i not in {j, l}} F_iu
                 = prod_{i != l} F_iu * sum_{j != l} y_j p_ju / F_ju,

        the last sum as exclusive prefix plus exclusive suffix sums (never a total minus
        the own term, which would cancel catastrophically when ``F_lu`` is tiny). Exact
        zeros ``F = 0`` (``p = 1`` at ``x = 1``) are counted instead of divided by: the
        leave-one-out products are those of the non-zero factors where at most the own
        factor is zero, and ``D`` keeps only the zero factor's term where exactly one other
        factor is zero. Divisions are by non-zero factors only (at least the dtype's
        spacing below 1), each multiplied back by a product that contains it, so they
        cost no accuracy; the recorded ``gains`` stays division-free for autograd.
        """
        xt = self._transposed(x)
        rows = xt.shape[1]
        hidden = xt.new_zeros(xt.shape)  # H, with the padding slot as the last row
        saved = []
        for key, bucket in self._buckets(xt):
            if bucket.elements.shape[1] == 1:
                # A target with one element: its leave-one-out product is empty (1), so it
                # adds the constant a_u p_ju to H and nothing to the derivative.
                hidden = hidden + self._constant_part(xt, key, bucket)
                continue
            factors = self._bucket_factors(xt, key, bucket)
            zero = others = None
            nonzero = factors
            if _has_zero(factors):  # exact zeros (p = 1 at x = 1), rarely
                zero = factors == 0
                nonzero = torch.where(zero, torch.ones_like(factors), factors)
                others = zero.sum(1, keepdim=True) - zero.to(torch.int64)  # zeros but own
            loo = nonzero.prod(1, keepdim=True) / nonzero  # prod_{i != l} of the non-zeros
            scale = self._bucket_scale(xt, key, bucket).unsqueeze(-1)
            term = loo * scale  # a_u p_lu prod_{i != l}, where no other factor is zero
            if others is not None:
                term = torch.where(others == 0, term, torch.zeros_like(term))
            table = self._cast("e" + key, bucket.elements, x, floating=False).reshape(-1)
            hidden = hidden.index_add(0, table, term.reshape(table.numel(), rows))
            coeffs = self._cast("c" + key, bucket.coeffs, x).unsqueeze(-1)
            saved.append((nonzero, loo * scale, zero, others, coeffs, table))
        rest = torch.rsub(xt[:-1], 1)
        hidden = hidden[:-1]
        gains = self._untransposed(rest * hidden, x.shape)

        def vjp(v: torch.Tensor) -> torch.Tensor:
            vt = v.to(x.dtype).reshape(rows, self._n).T
            y = torch.cat([vt * rest, vt.new_zeros((1, rows))], 0)
            out = xt.new_zeros(xt.shape)
            for nonzero, loo_scale, zero, others, coeffs, table in saved:
                g = coeffs * gather_rows(y, table).reshape(nonzero.shape)  # y_j p_ju
                d = loo_scale * _exclusive_sum(g / nonzero)
                if zero is not None:
                    lone = loo_scale * _exclusive_sum(g * zero)  # the one other zero's term
                    d = torch.where(others == 0, d, torch.where(others == 1, lone,
                                                                  torch.zeros_like(d)))
                out = out.index_add(0, table, d.reshape(table.numel(), rows))
            grad = -vt * hidden - out[:-1]
            return self._untransposed(grad, x.shape)

        return gains, vjp

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u min(1, sum_i p_iu x_i)``: the piecewise-linear upper bound of F."""
        import cvxpy as cp

        return self._weights.numpy() @ cp.minimum(1, self.matrix().T @ x), []

    def concave_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u (1 - exp(sum_i x_i log(1 - p_iu)))``: exponential-cone, exact at 0/1."""
        import cvxpy as cp

        e, t, p = self._entries
        with np.errstate(divide="ignore"):  # log1p(-1) = -inf, floored just below
            log_miss = np.maximum(np.log1p(-np.minimum(p, 1.0)), _LOG_MISS_FLOOR)
        L = sp.csr_array((log_miss, (e, t)), shape=(self.n, self.m))
        covered = np.flatnonzero(np.bincount(t, minlength=self.m) > 0)
        a = self._weights.numpy()[covered]
        # Targets nobody can detect contribute 0 and are left out of the cone program.
        return a @ (1 - cp.exp(L[:, covered].T @ x)), []

    def __repr__(self) -> str:
        return f"ProbabilisticCoverage(n={self.n}, m={self.m}, nnz={self.nnz})"
