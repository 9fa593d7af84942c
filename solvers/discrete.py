"""Discrete solvers: cost-scaled greedy, naive greedy, distorted greedy, enumeration.

All greedy variants share one batched loop over ``f.gains(mask)``: at step ``i`` pick
``argmax_e  alpha_i f(e|S) - beta * lam * w_e`` among unselected elements (ties to the
lowest index) and add it if that score is positive.

* CSG (``alpha = 1, beta = 2``, stop at the first non-positive score): the seed's
  Algorithm 1; ``f(S) - lam c(S) >= 1/2 f(OPT) - lam c(OPT)``. Nikolakaki et al., KDD 2021.
* Naive greedy (``alpha = 1, beta = 1``, stop): Nemhauser et al. 1978 applied to ``g``.
* Distorted greedy (``alpha_i = (1 - 1/k)^(k-i-1), beta = 1``, skip instead of stop):
  ``f(S) - lam c(S) >= (1 - 1/e) f(OPT) - lam c(OPT)``. Harshaw et al., ICML 2019.

The loop is vectorized over batch rows: rows that stop are frozen by a mask, and the
loop ends early once every row has stopped. The gains come from ``f.greedy_state``:
coverage functions update only the gains of elements sharing a target with the element
just added (same selections as re-evaluating ``f.gains(mask)``; scores that tie to within
the updates' rounding are settled from freshly summed gains, lowest index first), other
functions re-evaluate. Lazy CSG refreshes stale upper bounds with ``f.gains_at``, which
coverage functions evaluate locally.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from relax.base import GreedyState
from solvers.base import Solver
from solvers.problem import Problem
from solvers.registry import register

__all__ = ["CostScaledGreedy", "DistortedGreedy", "ExactEnumeration", "NaiveGreedy",
           "greedy_select"]

MAX_EXACT_N = 25


def greedy_select(problem: Problem, w: torch.Tensor, cost_scale: float,
                  distorted: bool = False, stop: bool = True,
                  incremental: bool = True) -> torch.Tensor:
    """Batched greedy on ``alpha_i f(e|S) - cost_scale * lam * w_e``; returns 0/1 masks.

    The gains come from ``f.greedy_state`` (``incremental=True``): coverage functions update
    them where they change after each pick, other functions re-evaluate ``f.gains``.
    ``incremental=False`` always re-evaluates (the reference path). ``w`` must already be
    validated (``problem.check_costs``): the masks built here are not re-checked.
    """
    f, lam, budget = problem.f, problem.lam, problem.budget
    state = f.greedy_state(w) if incremental else GreedyState(f, w)
    active = torch.ones(w.shape[:-1], dtype=torch.bool, device=w.device)
    penalty = cost_scale * lam * w
    for step in range(budget):
        gains = state.gains
        if distorted:
            gains = (1 - 1 / budget) ** (budget - step - 1) * gains
        score = (gains - penalty).masked_fill(state.mask.bool(), -math.inf)
        best, index = score.max(-1)  # first maximal index: ties to the lowest index
        if not state.exact:
            alpha = (1 - 1 / budget) ** (budget - step - 1) if distorted else 1.0
            best, index = _settle_near_ties(state, score, best, index, alpha, penalty)
        take = active & (best > 0)
        if stop:
            active = take
            if not bool(take.any()):
                break
        state.add(index, take)
    return state.mask


def _settle_near_ties(state: GreedyState, score: torch.Tensor, best: torch.Tensor,
                      index: torch.Tensor, alpha: float, penalty: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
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


def lazy_cost_scaled_greedy(problem: Problem, w: torch.Tensor, refresh: int = 8
                            ) -> torch.Tensor:
    """CSG with lazy evaluations (Minoux 1978): stale gains are upper bounds.

    By submodularity ``f(e|S)`` only shrinks as ``S`` grows, so last step's score bounds
    this step's. Each step refreshes the top candidates of every row until the top one is
    fresh; a fresh top is the exact argmax (ties still to the lowest index, because a stale
    element with an equal bound and a lower index is refreshed first). A refresh is one
    ``f.gains_at`` call for the ``refresh`` highest bounds of each row (refreshing any
    element is always valid, and several per round save rounds when many bounds are
    stale), which coverage functions evaluate locally (those elements' targets only).
    """
    f, budget = problem.f, problem.budget
    penalty = 2 * problem.lam * w
    mask = torch.zeros_like(w)
    bound = f.gains(mask, check=False) - penalty
    active = torch.ones(w.shape[:-1], dtype=torch.bool, device=w.device)
    width = max(1, min(refresh, w.shape[-1]))
    for _ in range(budget):
        fresh = torch.zeros_like(mask, dtype=torch.bool)
        bound = bound.masked_fill(mask.bool(), -math.inf)
        while True:
            best, index = bound.max(-1)
            idx = index.unsqueeze(-1)
            stale = active & (best > 0) & ~fresh.gather(-1, idx).squeeze(-1)
            if not bool(stale.any()):
                break
            # The maximum (lowest index among equal bounds: topk may pick another one) and
            # the next highest bounds; a repeated index just writes the same value twice.
            cand = idx if width == 1 else torch.cat([idx, bound.topk(width - 1, -1).indices], -1)
            top = bound.gather(-1, cand)
            # Selected elements (bound -inf) stay out; rows that are done keep their bounds.
            update = stale.unsqueeze(-1) & (top > -math.inf)
            true = f.gains_at(mask, cand, check=False) - penalty.gather(-1, cand)
            bound = bound.scatter(-1, cand, torch.where(update, true, top))
            fresh = fresh.scatter(-1, cand, fresh.gather(-1, cand) | update)
        take = active & (best > 0)
        mask = mask.scatter(-1, idx, torch.where(take, 1.0, mask.gather(-1, idx).squeeze(-1))
                            .unsqueeze(-1).to(mask.dtype))
        active = take
        if not bool(active.any()):
            break
    return mask


@register
class CostScaledGreedy(Solver):
    """Cost-Scaled Greedy: the seed's Algorithm 1 on ``f(e|S) - 2 lam w_e``.

    Returns 0/1 masks, no gradient. ``lazy=True`` uses lazy evaluations, same output.
    ``incremental=False`` re-evaluates every gain at every step instead of updating the
    ones that change (coverage functions; the reference path for benchmarks and tests).
    """

    name = "csg"
    description = "Cost-Scaled Greedy, 1/2-approximation (Nikolakaki et al. 2021; seed Alg. 1)"

    @dataclasses.dataclass(frozen=True)
    class Options:
        lazy: bool = False
        incremental: bool = True

        def validate(self) -> None:
            """No value constraints."""

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        if self.options.lazy:
            return lazy_cost_scaled_greedy(self.problem, w)
        return greedy_select(self.problem, w, cost_scale=2.0,
                             incremental=self.options.incremental)


@register
class NaiveGreedy(Solver):
    """Naive greedy on the unscaled gain ``f(e|S) - lam w_e`` (the seed's NG)."""

    name = "greedy"
    description = "naive greedy on f(e|S) - lam*w_e, no guarantee (Nemhauser et al. 1978)"

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return greedy_select(self.problem, w, cost_scale=1.0)


@register
class DistortedGreedy(Solver):
    """Distorted greedy: ``(1 - 1/k)^(k-i-1) f(e|S) - lam w_e`` at step ``i``."""

    name = "distorted-greedy"
    description = "distorted greedy, f - c >= (1-1/e) f(OPT) - c(OPT) (Harshaw et al. 2019)"

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
        return greedy_select(self.problem, w, cost_scale=1.0, distorted=True, stop=False)


@register
class ExactEnumeration(Solver):
    """The best subset of size ``<= k`` by enumerating all of them (``n <= 25``).

    Subsets are visited in increasing bitmask order (element ``i`` is bit ``i``); among
    equal values the first visited wins. ``f`` is evaluated once per subset per call, in
    chunks, and shared by all batch rows.
    """

    name = "exact"
    description = f"exact optimum by enumeration of all subsets of size <= k (n <= {MAX_EXACT_N})"

    @dataclasses.dataclass(frozen=True)
    class Options:
        chunk: int = 1 << 16

        def validate(self) -> None:
            """``chunk`` must be positive."""
            if self.chunk < 1:
                raise ValueError(f"chunk: must be >= 1, got {self.chunk}")

    def __init__(self, problem: Problem, **options: object) -> None:
        super().__init__(problem, **options)
        if problem.n > MAX_EXACT_N:
            raise ValueError(f"problem: exact enumeration refuses n = {problem.n} > "
                             f"{MAX_EXACT_N} (2^{problem.n} subsets); use csg")

    @torch.no_grad()
    def _solve(self, w: torch.Tensor) -> torch.Tensor:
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
