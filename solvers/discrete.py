"""Discrete solvers: cost-scaled greedy, naive greedy, distorted greedy, enumeration.

All greedy variants share one batched loop over ``f.gains(mask)``: at step ``i`` pick
``argmax_e  alpha_i f(e|S) - beta * lam * w_e`` among unselected elements (ties to the
lowest index) and add it if that score is positive.

* CSG (``alpha = 1, beta = 2``, stop at the first non-positive score): the seed's
  Algorithm 1; ``f(S) - lam c(S) >= 1/2 f(OPT) - lam c(OPT)``. Nikolakaki et al., KDD 2021.
* Naive greedy (``alpha = 1, beta = 1``, stop): Nemhauser et al. 1978 applied to ``g``.
* Distorted greedy (``alpha_i = (1 - 1/k)^(k-i-1), beta = 1``, skip instead of stop):
  ``f(S) - lam c(S) >= (1 - 1/e) f(OPT) - lam c(OPT)``. Harshaw et al., ICML 2019.

With a partition matroid (``Problem(groups=..., capacity=...)``) the candidates at each
step are the unselected elements whose group still has room (``|S cap r| < c_r``), and the
loop runs ``problem.budget`` steps; a row whose groups are all full has no candidate and
stops (or, distorted, skips). The feasible sets then form a matroid (a partition matroid
truncated to rank ``k``), on which greedy is a 1/2-approximation for monotone ``f`` at
``lam = 0``: Fisher, Nemhauser, Wolsey, "An analysis of approximations for maximizing
submodular set functions II", 1978.

The loop is vectorized over batch rows: rows that stop are frozen by a mask, and the
loop ends early once every row has stopped. The gains come from ``f.greedy_state``:
coverage functions update only the gains of elements sharing a target with the element
just added (same selections as re-evaluating ``f.gains(mask)``; scores that tie to within
the updates' rounding are settled from freshly summed gains, lowest index first), other
functions re-evaluate.

Where ``f.plan`` says ``greedy == "compiled"`` (coverage on CPU in float32/64, from
``tuning.greedy_compiled_min_elements`` elements), :func:`greedy_select` hands the whole
loop to ``f.compiled_greedy`` instead: each row's steps in one compiled call with lazy
evaluations (Minoux 1978), the gains summed as the torch loop settles its near ties, so
the selections are the torch loop's bit for bit; the torch loop stays the reference.
The three greedy solvers take the choice as their ``compiled`` option: ``None`` (default)
follows ``f.plan``, ``True`` requires the compiled greedy (``ValueError`` where it cannot
run), ``False`` runs the torch loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import torch

from relax.base import GreedyState, SetFunction
from solvers.base import Solver
from solvers.problem import Problem
from solvers.registry import register

__all__ = ["CostScaledGreedy", "DistortedGreedy", "ExactEnumeration", "GreedyOptions",
           "NaiveGreedy", "blocked", "count_feasible_sets", "exact_applies", "greedy_select"]

MAX_EXACT_N = 25
# With groups, exact enumerates feasible sets only, and refuses more than this many.
MAX_EXACT_SETS = 1 << MAX_EXACT_N


def blocked(problem: Problem, mask: torch.Tensor) -> torch.Tensor:
    """``(..., n)`` bool: elements that are not candidates for the sets ``mask``.

    An element is blocked once chosen and, with groups, once its group holds ``c_r``
    elements (``problem.room(mask) <= 0``).
    """
    out = mask.bool()
    if problem.has_groups:
        out = out | (problem.room(mask) <= 0)
    return out


def greedy_select(problem: Problem, w: torch.Tensor, cost_scale: float,
                  distorted: bool = False, stop: bool = True,
                  incremental: bool = True, compiled: bool | None = None) -> torch.Tensor:
    """Batched greedy on ``alpha_i f(e|S) - cost_scale * lam * w_e``; returns 0/1 masks.

    The gains come from ``f.greedy_state`` (``incremental=True``): coverage functions update
    them where they change after each pick, other functions re-evaluate ``f.gains``.
    ``incremental=False`` always re-evaluates (the reference path). With groups only
    elements whose group has room are candidates (:func:`blocked`). ``w`` must already be
    validated (``problem.check_costs``): the masks built here are not re-checked.

    Where ``f.plan`` says ``greedy == "compiled"`` (coverage on CPU, float32/64) and
    ``compiled`` is not ``False``, the whole loop runs in ``f.compiled_greedy`` instead,
    with the same selections; ``compiled=True`` asks for it wherever it can run
    (``ValueError`` elsewhere), ``compiled=False`` (or ``incremental=False``) keeps the
    torch loop.
    """
    f, lam, budget = problem.f, problem.lam, problem.budget
    penalty = cost_scale * lam * w
    if incremental and _run_compiled(f, w, compiled):
        alphas = ([(1 - 1 / budget) ** (budget - step - 1) for step in range(budget)]
                  if distorted else [1.0] * budget)
        groups, capacity = (problem.partition_on(w.device) if problem.has_groups
                            else (None, None))
        return f.compiled_greedy(penalty, alphas, stop, groups, capacity)
    state = f.greedy_state(w) if incremental else f.greedy_state(w, incremental=False)
    active = torch.ones(w.shape[:-1], dtype=torch.bool, device=w.device)
    for step in range(budget):
        gains = state.gains
        if distorted:
            gains = (1 - 1 / budget) ** (budget - step - 1) * gains
        out = blocked(problem, state.mask)
        score = (gains - penalty).masked_fill(out, -math.inf)
        best, index = score.max(-1)  # first maximal index: ties to the lowest index
        if not state.exact:
            alpha = (1 - 1 / budget) ** (budget - step - 1) if distorted else 1.0
            best, index = _settle_near_ties(state, score, best, index, alpha, penalty, out)
        take = active & (best > 0)
        if stop:
            active = take
            if not bool(take.any()):
                break
        state.add(index, take)
    return state.mask


def _run_compiled(f: SetFunction, w: torch.Tensor, wanted: bool | None) -> bool:
    """Whether :func:`greedy_select` runs ``f.compiled_greedy`` on ``w`` (see ``compiled``)."""
    if wanted is False:
        return False
    if wanted is None:
        return (w.device.type == "cpu"
                and f.plan(tuple(w.shape), w.dtype, w.device).greedy == "compiled")
    if not (f.has_compiled_greedy and w.device.type == "cpu"
            and w.dtype in (torch.float32, torch.float64)):
        raise ValueError(f"compiled: the compiled greedy runs coverage functions on float32/64 "
                         f"costs on CPU, not {f!r} on {w.dtype} costs on {w.device}")
    return True


def _settle_near_ties(state: GreedyState, score: torch.Tensor, best: torch.Tensor,
                      index: torch.Tensor, alpha: float, penalty: torch.Tensor,
                      out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-decide each row among the scores within rounding of its best one.

    An inexact (incrementally updated) state can break a tie that a full evaluation makes
    exact, or put a zero gain a rounding residue above 0. The candidates within
    ``state.tolerance()`` of the best score (and the best one itself when it is that close
    to 0) are scored again from ``state.gains_exact_at``, in increasing index order, so
    the first maximum is again the lowest index.
    """
    tol = alpha * state.tolerance()
    near = score >= (best - tol).unsqueeze(-1)
    counts = near.sum(-1)
    width = int(counts.max()) if counts.numel() else 0
    if width <= 1 and not bool((best.abs() <= tol).any()):
        return best, index
    width = max(width, 1)
    _, cand = score.topk(width, dim=-1)  # the near candidates are the top ones
    cand, _ = cand.sort(-1)
    ok = near.gather(-1, cand)
    exact = alpha * state.gains_exact_at(cand) - penalty.gather(-1, cand)
    best, pos = exact.masked_fill(~ok, -math.inf).max(-1)
    return best, cand.gather(-1, pos.unsqueeze(-1)).squeeze(-1)


@dataclasses.dataclass(frozen=True)
class GreedyOptions:
    """Options of ``greedy`` and ``distorted-greedy``.

    compiled: the compiled greedy of coverage functions (``f.compiled_greedy``, lazy
        evaluations, the torch loop's selections bit for bit). ``None`` (default) runs it
        where ``f.plan`` says so (coverage on CPU, float32/64), ``True`` requires it
        (``ValueError`` where it cannot run), ``False`` runs the torch loop.
    """

    compiled: bool | None = None

    def validate(self) -> None:
        """No value constraints (the type, ``bool | None``, is checked on parsing)."""


@register
class CostScaledGreedy(Solver):
    """Cost-Scaled Greedy: the seed's Algorithm 1 on ``f(e|S) - 2 lam w_e``.

    Returns 0/1 masks, no gradient.

    Options:
        incremental: update only the gains that change after each pick (coverage
            functions); ``False`` re-evaluates every gain at every step (the reference
            path for benchmarks and tests; it runs the torch loop).
        compiled: the compiled greedy of coverage functions (lazy evaluations, Minoux
            1978; the same selections). ``None`` (default) where ``f.plan`` says so,
            ``True`` requires it (``ValueError`` where it cannot run, or with
            ``incremental=False``), ``False`` the torch loop.
    """

    name = "csg"
    description = "Cost-Scaled Greedy, 1/2-approximation (Nikolakaki et al. 2021; seed Alg. 1)"
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        incremental: bool = True
        compiled: bool | None = None

        def validate(self) -> None:
            """``compiled=True`` only with ``incremental`` (types are checked on parsing)."""
            if self.compiled and not self.incremental:
                raise ValueError("compiled: True requires the compiled greedy, which "
                                 "incremental=False rules out (it runs the torch loop "
                                 "re-evaluating every gain)")

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return greedy_select(self.problem, w, cost_scale=2.0,
                             incremental=self.options.incremental,
                             compiled=self.options.compiled)


@register
class NaiveGreedy(Solver):
    """Naive greedy on the unscaled gain ``f(e|S) - lam w_e`` (the seed's NG).

    With groups and ``lam = 0`` it is the classic greedy on a matroid (the partition
    matroid truncated to rank ``k`` is one), so ``f(S) >= f(OPT) / 2`` for monotone ``f``
    (Fisher, Nemhauser, Wolsey 1978). Option ``compiled``: see :class:`GreedyOptions`.
    """

    name = "greedy"
    description = "naive greedy on f(e|S) - lam*w_e, no guarantee (Nemhauser et al. 1978)"
    supports_groups = True
    Options = GreedyOptions

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return greedy_select(self.problem, w, cost_scale=1.0, compiled=self.options.compiled)


@register
class DistortedGreedy(Solver):
    """Distorted greedy: ``(1 - 1/k)^(k-i-1) f(e|S) - lam w_e`` at step ``i``.

    Option ``compiled``: see :class:`GreedyOptions`.
    """

    name = "distorted-greedy"
    description = "distorted greedy, f - c >= (1-1/e) f(OPT) - c(OPT) (Harshaw et al. 2019)"
    supports_groups = True
    Options = GreedyOptions

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return greedy_select(self.problem, w, cost_scale=1.0, distorted=True, stop=False,
                             compiled=self.options.compiled)


def count_feasible_sets(problem: Problem, limit: int | None = None) -> int:
    """The number of feasible sets of ``problem`` (the empty set included).

    Without groups ``sum_{j <= min(k, n)} C(n, j)``; with groups the coefficient sum, up to
    degree ``k``, of ``prod_r sum_{j <= c_r} C(|r|, j) z^j`` (one factor per group). With
    ``limit``, counting stops once the count is known to exceed it and ``limit + 1`` is
    returned (``count_feasible_sets(p, MAX_EXACT_SETS) <= MAX_EXACT_SETS`` says whether
    ``exact`` accepts a grouped problem).
    """
    n = problem.n
    if not problem.has_groups:
        total = 0
        for j in range(min(problem.k, n) + 1):
            total += math.comb(n, j)
            if limit is not None and total > limit:
                return limit + 1
        return total
    return _Enumeration(problem, limit).total


class _Enumeration:
    """The feasible sets of a grouped problem, numbered ``0..total-1``, and their masks.

    A set takes one option per group (a subset of the group's elements of size ``j <=
    min(c_r, |r|)``) with sizes summing to at most the budget ``K``. ``ways[r][t]`` counts
    the choices for groups ``r..G-1`` with at most ``t`` elements in all,
    ``ways[r][t] = sum_j C(|r|, j) ways[r + 1][t - j]``, and a set's number is read in
    mixed radix from it (group-major, options by size then lexicographically): an index is
    turned into its set in ``G`` vectorized steps, so enumerating costs the number of
    feasible sets, not ``2^n`` or the product of the groups' option counts.
    """

    def __init__(self, problem: Problem, limit: int | None = None) -> None:
        """``limit``: stop counting (``total = limit + 1``) once more sets than it exist."""
        assert problem.groups is not None and problem.capacity is not None
        self.n = problem.n
        self.top = top = problem.budget
        ids = problem.groups.tolist()
        members: list[list[int]] = [[] for _ in range(problem.num_groups)]
        for e, r in enumerate(ids):
            members[r].append(e)
        self.members = members
        self.limits = [min(int(c), len(m), top) for c, m in zip(problem.capacity.tolist(),
                                                                 members, strict=True)]
        ways = [[1] * (top + 1)]
        for m, most in zip(reversed(members), reversed(self.limits), strict=True):
            after = ways[0]
            ways.insert(0, [sum(math.comb(len(m), j) * after[t - j]
                                for j in range(min(most, t) + 1)) for t in range(top + 1)])
            # ways[0][top] only grows with more groups: past the limit, stop counting.
            if limit is not None and ways[0][top] > limit:
                ways[0][top] = limit + 1
                break
        self.ways = ways
        self.total = ways[0][top]
        self._tables: dict[str, list[tuple[torch.Tensor, ...]]] = {}

    def tables(self, device: torch.device) -> list[tuple[torch.Tensor, ...]]:
        """Per group: ``(ways[r + 1], C(|r|, j), first option of size j, option table)``."""
        key = str(device)
        if key not in self._tables:
            out = []
            for r, (m, limit) in enumerate(zip(self.members, self.limits, strict=True)):
                width = max(limit, 1)
                blocks = []
                for j in range(limit + 1):  # padded with n, the spare column of masks()
                    combos = np.array(list(itertools.combinations(m, j)), dtype=np.int64)
                    block = np.full((combos.shape[0], width), self.n, dtype=np.int64)
                    block[:, :j] = combos.reshape(combos.shape[0], j)
                    blocks.append(block)
                table = torch.from_numpy(np.concatenate(blocks))
                comb = [math.comb(len(m), j) for j in range(limit + 1)]
                start = [sum(comb[:j]) for j in range(limit + 1)]
                out.append(tuple(torch.tensor(v, dtype=torch.int64, device=device)
                                 for v in (self.ways[r + 1], comb, start)) + (table.to(device),))
            self._tables[key] = out
        return self._tables[key]

    def masks(self, codes: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """``(C, n)`` 0/1 masks of the feasible sets numbered ``codes`` (``(C,)`` int64)."""
        q = codes.clone()
        t = torch.full_like(q, self.top)
        out = torch.zeros((q.shape[0], self.n + 1), dtype=dtype, device=q.device)
        for after, comb, start, table in self.tables(q.device):
            left = t.unsqueeze(-1) - torch.arange(comb.shape[0], device=q.device)  # (C, J)
            inner = torch.where(left >= 0, after[left.clamp(min=0)], 0)
            blocks = comb * inner
            ends = blocks.cumsum(-1)
            size = (q.unsqueeze(-1) >= ends).sum(-1, keepdim=True)  # this group's set size
            q = q - (ends.gather(-1, size) - blocks.gather(-1, size)).squeeze(-1)
            rest = inner.gather(-1, size).squeeze(-1)
            option = start[size.squeeze(-1)] + torch.div(q, rest, rounding_mode="floor")
            q = q % rest
            t = t - size.squeeze(-1)
            out.scatter_(-1, table[option], 1.0)  # padding points at the spare column n
        return out[:, :self.n]


def _bitmask_rank(masks: torch.Tensor) -> torch.Tensor:
    """``(C,)`` each row's rank in increasing bitmask order (element ``i`` is bit ``i``).

    Least-significant-digit radix sort: stable sorts by column ``0``, then ``1``, ...,
    ``n - 1``, so the last (the highest bit) decides first; works for any ``n``.
    """
    order = torch.arange(masks.shape[0], device=masks.device)
    for i in range(masks.shape[-1]):
        order = order[torch.sort(masks[order, i], stable=True).indices]
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.shape[0], device=order.device)
    return rank


def _precedes(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per row, whether mask ``a`` comes before mask ``b`` in increasing bitmask order."""
    diff = a != b
    pos = torch.arange(a.shape[-1], device=a.device).expand(a.shape)
    top = torch.where(diff, pos, -1).max(-1).values  # the highest differing bit
    return (top >= 0) & (a.gather(-1, top.clamp(min=0).unsqueeze(-1)).squeeze(-1) == 0)


def exact_applies(problem: Problem) -> bool:
    """Whether ``exact`` accepts ``problem``: ``n <= MAX_EXACT_N`` without groups, at
    most ``MAX_EXACT_SETS`` feasible sets with them (:func:`count_feasible_sets`)."""
    if not problem.has_groups:
        return problem.n <= MAX_EXACT_N
    return count_feasible_sets(problem, MAX_EXACT_SETS) <= MAX_EXACT_SETS


@register
class ExactEnumeration(Solver):
    """The best feasible set by enumerating all of them.

    Without groups: every subset of size ``<= k`` (``n <= 25``), visited in increasing
    bitmask order (element ``i`` is bit ``i``); among equal values the first visited wins.
    With groups: only the feasible sets (at most ``c_r`` per group and ``k`` in all, see
    :func:`count_feasible_sets`; at most ``2^25`` of them, whatever ``n``), numbered group
    by group; among equal values the one first in increasing bitmask order still wins.
    ``f`` is evaluated once per set per call, in chunks, and shared by all batch rows.
    """

    name = "exact"
    description = (f"exact optimum by enumerating the feasible sets (n <= {MAX_EXACT_N}, or "
                   f"<= 2^{MAX_EXACT_N} sets with groups)")
    supports_groups = True

    @dataclasses.dataclass(frozen=True)
    class Options:
        chunk: int = 1 << 16

        def validate(self) -> None:
            """``chunk`` must be positive."""
            if self.chunk < 1:
                raise ValueError(f"chunk: must be >= 1, got {self.chunk}")

    def __init__(self, problem: Problem, **options: object) -> None:
        super().__init__(problem, **options)
        self._sets: _Enumeration | None = None
        if problem.has_groups:
            sets = _Enumeration(problem, MAX_EXACT_SETS)
            if sets.total > MAX_EXACT_SETS:
                raise ValueError(f"problem: exact enumeration refuses more than "
                                 f"2^{MAX_EXACT_N} feasible sets (n = {problem.n}, "
                                 f"{problem.num_groups} groups, k = {problem.k}); use csg")
            self._sets = sets
        elif problem.n > MAX_EXACT_N:
            raise ValueError(f"problem: exact enumeration refuses n = {problem.n} > "
                             f"{MAX_EXACT_N} (2^{problem.n} subsets); use csg")

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        if self._sets is not None:
            return self._solve_feasible(w, self._sets)
        n, k, lam = self.problem.n, self.problem.budget, self.problem.lam
        bits = torch.arange(n, device=w.device)
        flat = w.reshape(-1, n)
        best_val = torch.full((flat.shape[0],), -math.inf, dtype=w.dtype, device=w.device)
        best_mask = torch.zeros_like(flat)
        for start in range(0, 1 << n, self.options.chunk):
            codes = torch.arange(start, min(start + self.options.chunk, 1 << n),
                                 device=w.device)
            masks = ((codes.unsqueeze(-1) >> bits) & 1).to(w.dtype)
            masks = masks[masks.sum(-1) <= k]
            if masks.shape[0] == 0:
                continue
            values = self.problem.f.value(masks) - lam * flat @ masks.T  # (B, C)
            val, idx = values.max(-1)
            better = val > best_val
            best_val = torch.where(better, val, best_val)
            best_mask = torch.where(better.unsqueeze(-1), masks[idx], best_mask)
        return best_mask.reshape(w.shape)

    def _solve_feasible(self, w: torch.Tensor, sets: _Enumeration) -> torch.Tensor:
        """Grouped problems: the feasible sets only, ties to the lowest bitmask."""
        n, lam = self.problem.n, self.problem.lam
        flat = w.reshape(-1, n)
        best_val = torch.full((flat.shape[0],), -math.inf, dtype=w.dtype, device=w.device)
        best_mask = torch.zeros_like(flat)
        for start in range(0, sets.total, self.options.chunk):
            codes = torch.arange(start, min(start + self.options.chunk, sets.total),
                                 device=w.device)
            masks = sets.masks(codes, w.dtype)
            values = self.problem.f.value(masks) - lam * flat @ masks.T  # (B, C)
            val, idx = values.max(-1)
            tied = values == val.unsqueeze(-1)
            if bool((tied.sum(-1) > 1).any()):  # the chunk is not in bitmask order
                key = torch.where(tied, _bitmask_rank(masks), masks.shape[0])
                idx = key.argmin(-1)
            cand = masks[idx]
            better = (val > best_val) | ((val == best_val) & _precedes(cand, best_mask))
            best_val = torch.where(better, val, best_val)
            best_mask = torch.where(better.unsqueeze(-1), cand, best_mask)
        return best_mask.reshape(w.shape)
