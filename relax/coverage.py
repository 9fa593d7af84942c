"""Weighted coverage: element ``i`` covers the targets ``T_i``;
``f(S) = sum_u a_u [u covered]``. With ``P_u(x) = prod_{i covers u} (1 - x_i)`` (the
probability that nobody covers u),

    F(x) = sum_u a_u (1 - P_u(x)),        gains_j(x) = sum_{u in T_j} a_u P_u(x).

The shared machinery (evaluations, ``gains_at``, greedy states, the compiled greedy) is
:class:`relax._target_products._TargetProducts`'s. ``gains_vjp`` needs no per-entry pass at
all here, only sparse products of the incidence ``A``: ``P = exp(A^T log(1 - x))``, the
gains ``A diag(a) P``, four products per D-CSG step (exact zeros counted apart).

Reference: Krause and Golovin, "Submodular Function Maximization", 2014.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from relax._kernels.layout import CoverageLayout, index_array
from relax._kernels.segments import expand_ranges
from relax._kernels.workspace import occurrences
from relax._target_products import _LOG_ZERO, _TargetProducts
from relax.incidence import read_entries, read_weights
from relax.tuning import KernelPlan

__all__ = ["CoverageLayout", "WeightedCoverage"]


def _log_space_products(incidence_t: Any, factors: torch.Tensor) -> torch.Tensor:
    """``prod_{i covers u} factors_i`` for every covered target ``u``: ``(m', B)``, as
    ``exp(A^T log factors)`` for the 0/1 incidence ``A``, one sparse product instead of a
    gather per entry (faster at scale: bench B3; within 1e-6 relative of the product in
    float32). Zero factors give ``log 0``, floored so that
    ``exp`` of any sum holding one is exactly 0 (a dense product would turn ``-inf * 0``
    into NaN), as is the product's.
    """
    logs = torch.log(factors).clamp_(min=_LOG_ZERO)
    return incidence_t.apply(logs).exp_()


class WeightedCoverage(_TargetProducts):
    """``f(S) = sum_u a_u [some i in S covers u]``.

    Args:
        incidence: ``(n, m)`` 0/1 matrix (a numpy array, torch tensor or
            ``scipy.sparse`` matrix: always read as a matrix) or index lists
            (``incidence[i]`` = targets covered by element ``i``). Nested Python lists are
            never read by a guess: see :mod:`relax.incidence` (equal-length lists of 0s
            and 1s are refused; ``np.asarray`` makes them a matrix, ``num_targets`` lists).
        weights: ``(m,)`` non-negative target weights ``a`` (default all ones).
        num_targets: ``m`` when ``incidence`` is index lists and trailing targets are
            covered by nobody.
    """

    has_coverage_layout = True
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

    def _weighted_incidence(self) -> Any:
        """``A diag(a)``: the incidence with each target's weight in its entries."""
        if "weighted_incidence" not in self._lazy:
            self._lazy["weighted_incidence"] = self._segments.incidence(
                coeffs=False, weights=self._weights.numpy())
        return self._lazy["weighted_incidence"]

    def _gains_vjp(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Closed-form derivative through sparse products of the incidence alone (no
        per-entry pass, so faster than the leave-one-out trees of probabilistic coverage:
        bench B2 compares the two). With ``V = A^T v`` and
        ``dP_u = a_u V_u``,

            d gains / dx_i (v) = -sum_{u in T_i} dP_u prod_{l != i, l covers u} (1 - x_l)
                               = -(A (dP * P))_i / (1 - x_i)      for x_i < 1,

        two sparse products and no per-entry work; the forward's ``P`` is
        ``exp(A^T log(1 - x))``, one more. Dividing by ``1 - x_i`` loses no accuracy:
        every ``P_u`` with ``u in T_i`` carries the factor ``1 - x_i``.

        Exact zero factors are the elements at ``x_i = 1``, few (D-CSG's saturated
        choices): with ``Q_u`` the product of ``u``'s non-zero factors and ``z_u`` its
        number of zero factors, ``P_u = Q_u [z_u = 0]`` and, at ``x_i = 1``, the
        leave-one-out product is ``Q_u [z_u = 1]``. ``Q`` replaces ``P`` in the one
        product over every target; ``z`` and the derivative at those elements are read
        from their own entries or by two more sparse products, as :meth:`plan` says
        (``zero_counts``; the products where launches cost more than they do).
        """
        rows = math.prod(x.shape[:-1])
        rest = torch.rsub(x.reshape(rows, self._n).T, 1)  # (n, B)
        incidence = self._incidence()
        weighted = self._weighted_incidence()
        at_one = rest == 0
        ones = torch.nonzero(at_one)  # (elements at 1, 2): element, batch column
        alone = cells = owner = None
        local = self.plan(tuple(x.shape), x.dtype, x.device).zero_counts == "local"
        divisor = rest
        if ones.shape[0] == 0:
            miss = _log_space_products(incidence.transposed, rest)
        else:
            divisor = rest.masked_fill(at_one, 1.0)  # the factors with each zero made 1
            nonzero = _log_space_products(incidence.transposed, divisor)
            if local:
                # Work on the entries of the elements at 1 only: every target with a zero
                # factor is one of their cells, and z_u is how often its cell occurs.
                cells, owner = self._target_cells(ones, rows, x)
                flat = nonzero.view(-1)
                alone = torch.index_select(flat, 0, cells).masked_fill_(
                    occurrences(cells, flat.numel()) != 1, 0.0)
                miss = nonzero
                flat.index_fill_(0, cells, 0.0)
            else:  # small: two more sparse products cost less than the index bookkeeping
                zeros = incidence.transposed.apply(at_one.to(x.dtype))
                alone = nonzero.masked_fill(zeros != 1, 0.0)
                miss = nonzero.masked_fill_(zeros != 0, 0.0)
        gains = self._untransposed(weighted.apply(miss), x.shape)

        def vjp(v: torch.Tensor) -> torch.Tensor:
            vt = v.to(x.dtype).reshape(rows, self._n).T
            dmiss = weighted.transposed.apply(vt)  # dP_u = a_u (A^T v)_u
            # At x_i = 1 every target of i has P_u = 0: the quotient is 0 there.
            grad = incidence.apply(dmiss * miss).div_(divisor).neg_()
            if alone is not None and local:
                terms = torch.index_select(dmiss.view(-1), 0, cells).mul_(alone)
                at = torch.zeros(ones.shape[0], dtype=x.dtype, device=x.device)
                grad.view(-1).index_copy_(0, ones[:, 0] * rows + ones[:, 1],
                                          at.index_add_(0, owner, terms).neg_())
            elif alone is not None:
                grad = torch.where(at_one, incidence.apply(dmiss * alone).neg_(), grad)
            return self._untransposed(grad, x.shape)

        return gains, vjp

    def coverage_layout(self) -> CoverageLayout:
        """The CSR arrays of the fused D-CSG kernels (:class:`CoverageLayout`):
        both groupings of the incidence over the covered targets, their weights and the
        singleton gains. Built once (O(nnz)) and cached."""
        if "coverage_layout" not in self._lazy:
            segments = self._segments
            covered = segments.covered.numpy()
            by_t, by_e = segments.by_target(), segments.by_element()
            weights = self._weights.numpy()[covered].astype(np.float64)
            t_ptr = np.concatenate([[0], np.cumsum(by_t.count.numpy()[covered])])
            e_ptr = np.concatenate([[0], np.cumsum(by_e.count.numpy())])
            e_tgt = segments.positions(by_e.index).numpy()
            owner = np.repeat(np.arange(self._n), by_e.count.numpy())
            singleton = np.bincount(owner, weights=weights[e_tgt], minlength=self._n)
            # exact in float64 below 2^53 entries
            reach = np.bincount(owner, weights=np.diff(t_ptr)[e_tgt],
                                minlength=self._n).astype(np.int64)
            self._lazy["coverage_layout"] = CoverageLayout(
                e_ptr=e_ptr.astype(np.uint64), e_tgt=index_array(e_tgt, len(covered)),
                t_ptr=t_ptr.astype(np.uint64), t_el=index_array(by_t.index.numpy(), self._n),
                weights=weights, singleton=np.ascontiguousarray(singleton, np.float64),
                reach=reach)
        return self._lazy["coverage_layout"]

    def _plan(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device
              ) -> KernelPlan:
        """Sparse products for ``gains_vjp``; on CPU, blocks of about
        ``tuning.sparse_block_entries`` ``(m' + n) x rows`` operand entries and never under
        ``tuning.sparse_min_block_rows`` rows (the products have no padded per-entry
        temporaries, so the trees' rule would split batches far too finely); exact zero
        factors counted locally above ``tuning.local_zero_entries`` rows x nnz."""
        rows = math.prod(shape[:-1])
        block = None
        if torch.device(device).type == "cpu":
            width = len(self._segments.covered) + self._n
            block = max(self.tuning.sparse_min_block_rows,
                        self.tuning.sparse_block_entries // width)
        local = rows * self.nnz > self.tuning.local_zero_entries
        return KernelPlan(block_rows=block,
                          greedy=self._greedy_kind(shape, self._segments.padded_size(),
                                                   dtype, device),
                          gains_vjp="sparse-products",
                          zero_counts="local" if local else "products")

    def _target_cells(self, pairs: torch.Tensor, rows: int, like: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """The entries of the (element, batch column) ``pairs``: their cells
        ``target position * rows + column`` in a ``(m', rows)`` block, and the pair each
        entry belongs to."""
        key = ("element targets", like.device)
        table = self._cast_cache.get(key)
        if table is None:
            by_e = self._segments.by_element()
            table = tuple(t.to(like.device) for t in
                          (by_e.start, by_e.count, self._segments.positions(by_e.index)))
            self._cast_cache[key] = table
        start, count, position = table
        element, column = pairs[:, 0], pairs[:, 1]
        entries, owner = expand_ranges(torch.index_select(start, 0, element),
                                 torch.index_select(count, 0, element))
        cells = torch.index_select(position, 0, entries)
        if rows == 1:  # one batch column: the cell is the target's position
            return cells, owner
        return cells.mul_(rows).add_(torch.index_select(column, 0, owner)), owner

    def __repr__(self) -> str:
        return f"WeightedCoverage(n={self.n}, m={self.m}, nnz={self.nnz})"
