"""The machinery weighted and probabilistic coverage share: closed-form multilinear
extensions over the sparse entries ``(element, target, coefficient)``.

Both are ``f(S) = sum_u a_u (1 - prod_{i in S} (1 - c_iu))`` (``c = 1`` on the incidence
for weighted coverage, ``c = p`` for probabilistic coverage). With
``P_u(x) = prod_i (1 - c_iu x_i)``,

    F(x) = sum_u a_u (1 - P_u(x)),
    gains_j(x) = (1 - x_j) sum_u a_u c_ju prod_{i != j} (1 - c_iu x_i),

the leave-one-out product taken as exclusive prefix times suffix products, never by
division, so ``x_i = 1`` and ``c = 1`` stay finite. Both cost O(nnz) per evaluation.

Fast paths, all giving the same values as the formulas above (to rounding):

* evaluations run batch-last (``x^T``, rows of the batch contiguous) through padded
  per-target tables and a sparse ``(n, m')`` product, never a dense ``(batch, n, m)``;
* ``gains_at`` reads only the targets of the requested elements and their entries;
* ``gains_vjp`` differentiates ``gains`` in closed form (no autograd graph), for D-CSG;
* ``greedy_state`` updates the discrete gains of growing sets where they change
  (:class:`~relax._kernels.coverage_state.CoverageGreedyState`), so a greedy step costs
  the chosen element's neighbourhood instead of ``O(nnz)``, and the greedy solvers run
  in one compiled call on CPU (:meth:`_TargetProducts.compiled_greedy`).

Reference: Krause and Golovin, "Submodular Function Maximization", 2014 (coverage);
El-Arini et al., KDD 2009 (probabilistic coverage).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from relax._kernels import greedy_compiled
from relax._kernels.coverage_state import CoverageGreedyState, ReevaluatedCoverageState
from relax._kernels.layout import index_array
from relax._kernels.products import GroupLayout, leave_one_out, leave_one_out_tangent, swap_index
from relax._kernels.segments import Segments, expand_ranges, gather_rows, segment_reduce
from relax._kernels.workspace import scratch
from relax.base import GreedyState, SetFunction
from relax.tuning import KernelPlan

__all__: list[str] = []  # private: the base of the coverage functions

# log(1 - p) is -inf at p = 1; the exponential-cone relaxation uses this floor instead,
# which changes f at 0/1 points by at most a_u * 1e-12 per target.
_LOG_MISS_FLOOR = math.log(1e-12)
# Stands for log 0 in log-space products: exp of any sum holding it is 0 in every float
# dtype (float64 underflows below -745), and it stays finite, so 0 * it is 0.
_LOG_ZERO = -1e4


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


@dataclass(frozen=True)
class _ProductTables:
    """The padded buckets of width >= 2 of one layout, concatenated (see
    :meth:`_TargetProducts._gains_vjp`): entry ``e`` reads element ``elements[e]``."""

    elements: torch.Tensor  # (E,) long, padding points at the zero slot n
    siblings: torch.Tensor  # (E,) long: elements with the entries of every pair exchanged
    neg_coeffs: torch.Tensor  # (E, 1): -c of the sibling entry
    scale: torch.Tensor  # (E, 1): a_u c_iu, 0 on padding
    layout: GroupLayout  # the buckets' (targets, width), widths increasing
    constant: torch.Tensor | None  # (n + 1, 1): sum of a_u c_ju over one-element targets


class _TargetProducts(SetFunction):
    """Shared machinery: ``F = sum_u a_u (1 - prod_i (1 - c_iu x_i))`` over sparse entries.

    Evaluations work batch-last: a batch ``(..., n)`` becomes ``x^T`` of shape ``(n + 1, B)``
    (a zero row for the padding slot), each bucket gathers whole rows of it, so every
    kernel is contiguous in the batch and the per-target results ``(m', B)`` (the ``m'``
    targets some element touches) meet the ``(n, m')`` incidence in one sparse product.

    Kernels are chosen in :meth:`plan` from ``self.tuning`` (:mod:`relax.tuning`).
    """

    has_closed_form_vjp = True
    has_lp_relaxation = True
    has_compiled_greedy = True
    # Coefficients are all 1 (weighted coverage): the factors skip a multiplication.
    _unit_coeffs = False

    def __init__(self, elements: np.ndarray, targets: np.ndarray, coeffs: np.ndarray,
                 n: int, m: int, weights: np.ndarray) -> None:
        super().__init__(n)
        self.m = m
        self._entries = (elements, targets, coeffs)
        self._segments = Segments(elements, targets, coeffs, n, m)
        self._weights = torch.from_numpy(weights)
        self._lazy: dict[str, Any] = {}

    @property
    def entries(self) -> int:
        """``n`` plus the incidences."""
        return self.n + self.nnz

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

    def _bucket_factors(self, xt: torch.Tensor, key: str, bucket: Any,
                        rest: torch.Tensor | None = None) -> torch.Tensor:
        """``1 - c_iu x_i`` for one bucket: ``(m_b, L, B)``. ``rest``: ``1 - xt`` when the
        caller has it (unit coefficients then gather the factors directly, one pass less
        per bucket)."""
        table = self._cast("e" + key, bucket.elements, xt, floating=False)
        shape = table.shape + (xt.shape[1],)
        if self._unit_coeffs and rest is not None:
            return gather_rows(rest, table.reshape(-1)).reshape(shape)
        gathered = gather_rows(xt, table.reshape(-1)).reshape(shape)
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
        rest = torch.rsub(xt, 1) if self._unit_coeffs else None  # (n + 1, B): cheap
        for key, bucket in self._buckets(xt):
            factors = self._bucket_factors(xt, key, bucket, rest)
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
        pos1, own1 = expand_ranges(by_e.start[elem], by_e.count[elem])
        target = by_e.index[pos1]
        row1 = row[own1]
        pos2, own2 = expand_ranges(by_t.start[target], by_t.count[target])
        other = by_t.index[pos2]
        xs = flat_x[row1[own2] * n + other]
        if self._unit_coeffs:
            factors = 1 - xs
        else:
            factors = 1 - by_t.coeffs[pos2] * xs
            # Leave the element itself out of its own product (the (1 - x_j) goes outside).
            factors = torch.where(other == elem[own1][own2], torch.ones_like(factors), factors)
        prods = segment_reduce(factors, "prod", by_t.count[target])
        contrib = self._cast("a", self._weights, x)[target] * prods
        if not self._unit_coeffs:
            contrib = contrib * by_e.coeffs[pos1]
        out = segment_reduce(contrib, "sum", by_e.count[elem])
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

    def _product_tables(self, xt: torch.Tensor) -> _ProductTables:
        """The buckets of width >= 2 concatenated, for :meth:`_gains_vjp` (cached per
        bucket layout, device and dtype)."""
        tag, buckets = self._segments.buckets_for(xt.shape[1])
        key = ("products" + tag, xt.device, xt.dtype)
        tables = self._cast_cache.get(key)
        if tables is not None:
            return tables
        weights = self._weights
        elements, coeffs, scale, blocks = [], [], [], []
        constant = torch.zeros(self._n + 1, dtype=torch.float64)
        for bucket in buckets:
            # a_u c_ju per entry (0 on padding), from float64
            entry_scale = bucket.coeffs * weights[bucket.targets].unsqueeze(-1)
            rows, width = bucket.elements.shape
            if width == 1:  # one element per target: the leave-one-out product is 1
                constant.index_add_(0, bucket.elements.reshape(-1), entry_scale.reshape(-1))
                continue
            elements.append(bucket.elements.reshape(-1))
            coeffs.append(bucket.coeffs.reshape(-1))
            scale.append(entry_scale.reshape(-1))
            blocks.append((rows, width))
        def cast(parts: list[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
            joined = torch.cat(parts) if parts else torch.zeros(0, dtype=dtype)
            return joined.to(device=xt.device, dtype=dtype)
        # The trees take their factors pair-exchanged (gathered through ``siblings``): the
        # first level's exchange then costs nothing.
        entries = cast(elements, torch.int64)
        swap = swap_index(entries.numel(), xt.device)
        tables = _ProductTables(
            elements=entries,
            siblings=entries[swap],
            neg_coeffs=-cast(coeffs, xt.dtype)[swap].unsqueeze(-1),
            scale=cast(scale, xt.dtype).unsqueeze(-1),
            layout=GroupLayout.of(blocks),
            constant=constant.to(device=xt.device, dtype=xt.dtype).unsqueeze(-1)
            if bool(constant.any()) else None)
        self._cast_cache[key] = tables
        return tables

    def _entry_factors(self, xt: torch.Tensor, tables: _ProductTables) -> torch.Tensor:
        """``1 - c_iu x_i`` of every entry's sibling (the other entry of its pair) in the
        concatenated tables: ``(E, B)``, in the scratch buffer ``coverage.factors``."""
        return _gather_into(xt, tables.siblings, "coverage.factors").mul_(
            tables.neg_coeffs).add_(1)

    def _gains_vjp(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Closed-form gains and their derivative through leave-one-out trees (probabilistic
        coverage; weighted coverage overrides this with sparse products).

        With ``F_iu = 1 - c_iu x_i``, ``H_j = sum_u a_u c_ju prod_{i != j} F_iu`` and
        ``gains = (1 - x) H``. With ``y = v (1 - x)``,

            vjp(v)_l = -v_l H_l - sum_u a_u c_lu D_lu,
            D_lu = sum_{j != l} y_j c_ju prod_{i not in {j, l}} F_iu,

        ``D`` the derivative of the leave-one-out products along ``dF_j = y_j c_ju``
        (:func:`relax._kernels.products.leave_one_out_tangent`). Both trees are division-free, so
        exact zeros (``x_i = 1``, ``p = 1``) need no special case, and no host
        synchronization is made. Targets touched by one element contribute the constant
        ``a_u c_ju`` to ``H`` and nothing to the derivative. The vjp keeps only ``x`` and
        ``H``: it recomputes the factors (one to three passes) rather than holding them per
        step.
        """
        xt = self._transposed(x)
        rows = xt.shape[1]
        tables = self._product_tables(xt)
        rest = torch.rsub(xt[:-1], 1)
        hidden = xt.new_zeros(xt.shape)  # H, with the padding slot as the last row
        if tables.elements.numel():
            factors = self._entry_factors(xt, tables)
            loo = leave_one_out(factors, tables.layout, tables.scale)  # in place
            hidden.index_add_(0, tables.elements, loo)
            del factors, loo
        if tables.constant is not None:
            hidden.add_(tables.constant)
        hidden = hidden[:-1]
        gains = self._untransposed(rest * hidden, x.shape)

        def vjp(v: torch.Tensor) -> torch.Tensor:
            vt = v.to(x.dtype).reshape(rows, self._n).T
            grad = -vt * hidden
            if tables.elements.numel():
                y = torch.cat([vt * rest, vt.new_zeros((1, rows))], 0)
                factors = self._entry_factors(xt, tables)
                # The tangent -y c makes D enter with a plus sign (one pass less).
                tangent = _gather_into(y, tables.siblings, "coverage.tangent")
                tangent.mul_(tables.neg_coeffs)
                d = leave_one_out_tangent(factors, tangent, tables.layout, tables.scale)
                spread = scratch("coverage.spread", tuple(xt.shape), xt).zero_()
                spread.index_add_(0, tables.elements, d)
                grad.add_(spread[:-1])
            return self._untransposed(grad, x.shape)

        return gains, vjp

    def lp_relaxation(self, x: Any) -> tuple[Any, list[Any]]:
        """``sum_u a_u min(1, sum_i c_iu x_i)``: concave, exact at 0/1 points (coverage),
        the piecewise-linear upper bound of ``F`` (probabilistic coverage)."""
        import cvxpy as cp

        return self._weights.numpy() @ cp.minimum(1, self.matrix().T @ x), []

    def _plan(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
              ) -> KernelPlan:
        """Blocks of about ``tuning.tree_block_entries`` padded entries on CPU (whole
        batches elsewhere), the leave-one-out trees for ``gains_vjp``, and the
        incremental greedy state from ``tuning.greedy_incremental_entries`` rows x padded
        entries on ground sets of ``tuning.greedy_incremental_min_elements`` or more
        (below either, re-evaluating costs less than the update's bookkeeping); the
        compiled greedy (:meth:`compiled_greedy`) instead on CPU in float32/64 from
        ``tuning.greedy_compiled_min_elements`` elements where numba is importable."""
        padded = self._segments.padded_size()
        block = (max(1, self.tuning.tree_block_entries // max(1, padded))
                 if torch.device(device).type == "cpu" else None)
        return KernelPlan(block_rows=block,
                          greedy=self._greedy_kind(shape, padded, dtype, device),
                          gains_vjp="trees")

    def _greedy_kind(self, shape: tuple[int, ...], padded: int, dtype: torch.dtype,
                     device: torch.device) -> str:
        if (torch.device(device).type == "cpu" and dtype in greedy_compiled.DTYPES
                and self.n >= self.tuning.greedy_compiled_min_elements
                and greedy_compiled.available()):
            return "compiled"
        return self._greedy_state_kind(shape, padded)

    def _greedy_state_kind(self, shape: tuple[int, ...], padded: int) -> str:
        """The torch greedy state's kind: ``"incremental"`` or ``"reevaluate"``."""
        rows = math.prod(shape[:-1])
        if (self.n >= self.tuning.greedy_incremental_min_elements
                and rows * padded >= self.tuning.greedy_incremental_entries):
            return "incremental"
        return "reevaluate"

    def greedy_state(self, like: torch.Tensor, incremental: bool | None = None
                     ) -> GreedyState:
        """Incremental marginal gains (:class:`CoverageGreedyState`) from the incremental
        cut-offs of :meth:`plan` (also where it plans the compiled greedy, which has no
        state) or ``incremental``, re-evaluated ones otherwise
        (:class:`ReevaluatedCoverageState`); both settle near ties from canonical sums."""
        if incremental is None:
            kind = self._greedy_state_kind(tuple(like.shape), self._segments.padded_size())
            incremental = kind == "incremental"
        if incremental:
            return CoverageGreedyState(self, like)
        return ReevaluatedCoverageState(self, like)

    def compiled_greedy(self, penalty: torch.Tensor, alphas: list[float], stop: bool,
                        groups: torch.Tensor | None = None,
                        capacity: torch.Tensor | None = None) -> torch.Tensor:
        """The greedy solvers' selections in one compiled call (numba, float32/64 on CPU):
        at step ``i`` the candidate maximizing ``alphas[i] f(j | S) - penalty_j`` (ties to
        the lowest index), added if that score is positive; otherwise the row stops
        (``stop``) or skips the step. Candidates are the unselected elements whose group
        has room (``groups``/``capacity``: the partition matroid, or ``None``).

        Gains are the canonical sums by which the torch greedy states settle near ties,
        so the 0/1 masks (``penalty``'s shape and dtype) equal the torch loop's
        (:mod:`relax._kernels.greedy_compiled`, lazy evaluations).
        """
        return greedy_compiled.greedy_rows(
            self._greedy_tables(penalty), self._unit_coeffs, penalty, alphas, stop,
            None if groups is None else groups.cpu().numpy(),
            None if capacity is None else capacity.cpu().numpy())

    def _greedy_tables(self, like: torch.Tensor) -> tuple[np.ndarray, ...]:
        """The by-element table of the compiled greedy in ``like``'s dtype (cached):
        ``(start, count, targets, c, 1 - c, a, gains at the empty set)``, rounded as the
        torch states round them."""
        key = ("greedy tables", like.device, like.dtype)
        tables = self._cast_cache.get(key)
        if tables is None:
            by_e, _ = self._compressed(like)
            weights = np.ascontiguousarray(self._cast("a", self._weights, like).numpy())
            # Unsigned indices, uint32 where they fit (relax._kernels.layout: numba wraps
            # signed ones, and the streamed index width is memory traffic).
            tables = (by_e.start.numpy().astype(np.uint64),
                      by_e.count.numpy().astype(np.uint64),
                      index_array(by_e.index.numpy(), weights.shape[0]),
                      np.ascontiguousarray(by_e.coeffs.numpy()),
                      np.ascontiguousarray(torch.rsub(by_e.coeffs, 1).numpy()), weights)
            tables += (greedy_compiled.singleton_gains(tables, self._unit_coeffs),)
            self._cast_cache[key] = tables
        return tables


def _gather_into(t: torch.Tensor, index: torch.Tensor, name: str) -> torch.Tensor:
    """``t[index]`` for a ``(rows, B)`` block, written into the scratch buffer ``name``."""
    out = scratch(name, (index.shape[0], t.shape[1]), t)
    if t.shape[1] == 1:  # one column: the flat gather is several times faster on CPU
        torch.index_select(t[:, 0], 0, index, out=out[:, 0])
    else:
        torch.index_select(t, 0, index, out=out)
    return out
