"""Fused D-CSG for weighted coverage on CPU: each row's ``k`` steps, forward and
backward, in one compiled loop (numba) that touches only what a step changes.

The torch path (:mod:`solvers.dcsg`) pays four sparse products over every incidence per
step. Three facts about D-CSG on coverage let a step skip most of them, with the same
result to rounding:

* **The factors move rarely.** ``P_u = prod_{i covers u} (1 - s_i)`` changes only at
  targets of coordinates whose factor ``1 - s_i`` changes in the working dtype, so
  ``a_u P_u`` is updated in place by the ratio ``(1 - s_i') / (1 - s_i)`` over their
  entries, each overwritten value logged for the backward (an undo log).
* **Gains only fall** (``P`` never grows, ``a >= 0``). A gain evaluated at an earlier
  step bounds today's from above. With ``p_j <= exp(z_j - max z)``, a coordinate whose
  bounded logit lies more than ``-log(tiny)`` below the largest exact logit has ``p_j``
  under the dtype's smallest normal, which D-CSG flushes to 0 (:mod:`relax.denormals`).
  Only the others are re-evaluated (``gains_j = sum_{u in T_j} a_u P_u``): lazy greedy's
  bound applied to the relaxed step (Minoux 1978).
* **The backward needs few coordinates.** A step's cotangent lives on its softmax
  support, and the gradient with respect to ``s`` before step ``t`` is read later only on
  the supports of the steps before ``t``: its vector-Jacobian product is evaluated there.

What remains is random access to ``a P`` and ``dP`` at the targets of a few high-gain
rows, evaluated again and again. A call gives targets local ids in the order its rows
first read them (:class:`Local`), so those rows' targets share cache lines. Ids are
labels: every sum runs over the same entries in the same order, so results do not change.

Per step the kernels cost ``O(n)`` plus the entries of the moved, re-evaluated and
supported coordinates. Sums are float64; ``s``, ``1 - s`` and ``p`` are rounded to the
working dtype as the torch path keeps them. The stop branch, Gumbel noise, ``hard``
(straight-through) and exact ones (``s_i = 1``: leave-one-out products taken explicitly)
follow :func:`solvers.dcsg._step_in_place` and :func:`solvers.dcsg._backward_block`.

A partition matroid (:class:`Partition`) scales each step by its groups' room, ``rho_j =
clip(c_r - sum_{i in r} s_i, 0, 1)``, as :func:`solvers.dcsg._grouped_step_in_place` and
:func:`solvers.dcsg._grouped_backward_block` do. ``rho >= 0``, so a stale gain still
bounds the scaled logit; the tape keeps each step's rooms and unscaled gains. Without
groups ``rho = 1``, which leaves every product exact.

Reference: the seed's D-CSG; M. Minoux, "Accelerated greedy algorithms for maximizing
submodular set functions", 1978 (the lazy bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from relax.coverage import CoverageLayout
from solvers._prefetch import prefetch_row

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
    numba = None

__all__ = ["FusedTape", "Local", "Partition", "available", "fused_backward", "fused_forward"]

DTYPES = (torch.float32, torch.float64)


def available() -> bool:
    """Whether the compiled kernels can run (numba importable)."""
    return numba is not None


@dataclass
class FusedTape:
    """What the backward of a batch of rows needs, sparse: per row its last ``1 - s``,
    each coordinate's first supported step, and per step the choice, the stop
    probability, the coordinates with a non-zero probability (index order, with it), the
    coordinates whose factor moved (with ``1 - s`` before) and the undo log of ``a P``
    over their entries. Lists hold the rows one after the other: row ``r``'s part of
    ``moved`` / ``moved_rest``, ``nonzero`` / ``nonzero_p`` and ``log_value`` starts at
    ``starts[0, r]``, ``starts[1, r]`` and ``starts[2, r]``, its steps' ends relative to
    that start in ``moved_end[r]`` and ``nonzero_end[r]``. :meth:`rests` and
    :meth:`probs` give the dense per-step arrays."""

    rest: np.ndarray  # (R, n) working dtype: 1 - s after the last step
    first: np.ndarray  # (R, n) int64: the first step with p_j > 0 (k where none)
    choice: np.ndarray  # (R, k) int64: the argmax of each step's softmax (n: stop)
    stop_p: np.ndarray  # (R, k) working dtype: the stop probability of each step
    moved: np.ndarray  # (M,) int64: the coordinates whose factor moved, step by step
    moved_rest: np.ndarray  # (M,) working dtype: their 1 - s before the step moved it
    moved_end: np.ndarray  # (R, k) int64
    nonzero: np.ndarray  # (S,) int64: the coordinates with p > 0, step by step
    nonzero_p: np.ndarray  # (S,) working dtype: their probabilities
    nonzero_end: np.ndarray  # (R, k) int64
    log_value: np.ndarray  # (L,) working dtype: a P over their entries before each moved them
    starts: np.ndarray  # (3, R + 1) int64: each row's start in the three lists
    weighted_miss: np.ndarray  # (R, m') working dtype: a P after the last step, by local id
    # The forward's local target ids (see _forward_rows_kernel), valid on the rows it read:
    local_tgt: np.ndarray  # (nnz,) like CoverageLayout.e_tgt, each entry's local id
    target_of: np.ndarray  # (m',) the layout's target of each local id
    row_end: np.ndarray  # (n,) int64: one past the largest local id in each row read
    row_targets: np.ndarray  # (R,) int64: the ids assigned by the end of each row
    # With groups (else (R, 0, 0)): each step's room c_r - sum_{i in r} s_i per element,
    # and the unscaled gain d = gains - 2 lam w (1 - s) on the step's support.
    rooms: np.ndarray  # (R, k, n) working dtype
    dvals: np.ndarray  # (R, k, n) working dtype
    partition: Partition | None  # the groups the forward ran with (None: without)

    def rests(self, row: int) -> np.ndarray:
        """Row ``row``'s ``1 - s`` before each step, ``(k, n)``: the last one with the
        moves undone step by step."""
        k = self.choice.shape[1]
        out = np.empty((k, self.rest.shape[1]), self.rest.dtype)
        rest = self.rest[row].copy()
        moved = self.moved[self.starts[0, row]:self.starts[0, row + 1]]
        before = self.moved_rest[self.starts[0, row]:self.starts[0, row + 1]]
        ends = np.concatenate([[0], self.moved_end[row]])
        for t in range(k - 1, -1, -1):
            rest[moved[ends[t]:ends[t + 1]]] = before[ends[t]:ends[t + 1]]
            out[t] = rest
        return out

    def probs(self, row: int) -> np.ndarray:
        """Row ``row``'s softmax at each step, ``(k, n + 1)`` (the stop last)."""
        k, n = self.choice.shape[1], self.rest.shape[1]
        out = np.zeros((k, n + 1), self.rest.dtype)
        out[:, n] = self.stop_p[row]
        index = self.nonzero[self.starts[1, row]:self.starts[1, row + 1]]
        value = self.nonzero_p[self.starts[1, row]:self.starts[1, row + 1]]
        ends = np.concatenate([[0], self.nonzero_end[row]])
        for t in range(k):
            out[t, index[ends[t]:ends[t + 1]]] = value[ends[t]:ends[t + 1]]
        return out


@dataclass(frozen=True)
class Partition:
    """A partition matroid as the kernels take it: each element's group id (``(n,)``
    int64, ``0 .. G-1``) and each group's capacity (``(G,)`` float64)."""

    groups: np.ndarray
    capacity: np.ndarray

    @property
    def size(self) -> int:
        return int(self.capacity.shape[0])


_NO_GROUPS = Partition(np.zeros(0, np.int64), np.zeros(0, np.float64))


class Local(NamedTuple):
    """A batch's local target ids, assigned in the order its rows first read targets:
    ``e_tgt`` the layout's rows in them (valid where ``mapped``), ``local_of`` each
    target's id (``m'`` while it has none), ``target_of`` the inverse, ``weights`` the
    ``a_u`` by id in the working dtype."""

    e_tgt: np.ndarray  # (nnz,) like CoverageLayout.e_tgt
    local_of: np.ndarray  # (m',)
    target_of: np.ndarray  # (m',)
    weights: np.ndarray  # (m',) working dtype
    mapped: np.ndarray  # (n,) bool: the rows written in local ids
    row_end: np.ndarray  # (n,) int64: one past the largest id in each mapped row
    fresh: np.ndarray  # (longest row,) int64 scratch: a row's positions without an id


# Clearing dP by one sequential sweep over its m targets costs about as much as this many
# of the scatter's random writes (B3, 10^6 entries: 0.27 against 1.56 ns per entry).
_SWEEP_PER_ENTRY = 6

if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)
    # Sums may be reordered (vectorized gathers); nothing else is relaxed.
    _jit_sums = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})

    @_jit_sums
    def _gain(j: int, e_ptr: Any, e_tgt: Any, weighted_miss: Any) -> float:
        acc = 0.0
        for q in range(e_ptr[j], e_ptr[j + 1]):
            acc += weighted_miss[e_tgt[q]]
        return acc

    @_jit
    def _localize(j: int, e_ptr: Any, e_tgt: Any, weights: Any, local: Local,
                  weighted_miss: Any, assigned: int) -> int:
        """Row ``j`` in local target ids, written to ``local.e_tgt``: a target seen for
        the first time gets the next free id, and its ``a_u`` (in the working dtype) goes
        to ``local.weights`` and ``weighted_miss``. Returns the number of ids assigned."""
        unset = local.local_of.shape[0]  # no local id reaches m'
        begin = e_ptr[j]
        width = np.int64(e_ptr[j + 1] - begin)
        row = local.e_tgt[begin:begin + width]
        fresh = local.fresh
        # Branch-free: gather the ids, list the positions without one (a row's targets
        # are distinct, so none repeats), then number those in row order.
        count = 0
        for e in range(width):
            v = local.local_of[e_tgt[begin + np.uint64(e)]]
            row[e] = v
            fresh[count] = e
            count += v == unset
        for c in range(count):
            e = fresh[c]
            u = e_tgt[begin + np.uint64(e)]
            v = assigned + c
            row[e] = v
            local.local_of[u] = v
            local.target_of[v] = u
            local.weights[v] = weights[u]
            weighted_miss[v] = local.weights[v]
        largest = -1
        for e in range(width):
            largest = max(largest, np.int64(row[e]))
        local.row_end[j] = largest + 1
        local.mapped[j] = True
        return assigned + count

    @_jit
    def _penalty(costs: Any, lam2: float) -> Any:
        """``2 lam w`` in float64 for one row of costs (as torch's float64 product)."""
        out = np.empty(costs.shape[0], np.float64)
        for j in range(costs.shape[0]):
            out[j] = lam2 * np.float64(costs[j])
        return out

    @_jit
    def _grown(buffer: Any, used: int, need: int) -> Any:
        """``buffer`` with room for ``need`` entries: itself, or a copy of its first
        ``used`` entries into one at least twice as long."""
        if need <= buffer.shape[0]:
            return buffer
        out = np.empty(max(need, 2 * buffer.shape[0]), buffer.dtype)
        out[:used] = buffer[:used]
        return out

    @_jit
    def _logit(gain: float, penalty: float, rest: float, rho: float, noise: Any,
               has_noise: bool, t: int, j: int, tau: float) -> float:
        """``(rho_j (gain - 2 lam w_j (1 - s_j)) + G_tj) / tau`` (``rho_j = 1`` without
        groups: the product is exact, so the logit is bitwise the ungrouped one)."""
        z = rho * (gain - penalty * rest)
        if has_noise:
            z += noise[t, j]
        return z / tau

    @_jit
    def _forward_kernel(e_ptr: Any, e_tgt: Any, weights: Any, singleton: Any, penalty: Any,
                        noise: Any, has_noise: bool, tau: float, hard: bool, tiny: float,
                        s: Any, rest: Any, stop_p: Any, first: Any, choice: Any,
                        moved_end: Any, nonzero_end: Any, grouped: bool, groups: Any,
                        capacity: Any, rooms: Any, dvals: Any, weighted_miss: Any,
                        lists: Any, ends: Any, local: Local) -> Any:
        """One row's ``k`` steps from ``s = 0`` (``rest = 1 - s`` kept beside it); its
        tape appended to the batch's ``lists`` (``moved``, ``moved_rest``, ``nonzero``,
        ``nonzero_p``, ``log_value``, each doubled when full) after their ``ends``, its
        rows given local target ids as it first reads them (``local``; ``ends[3]`` ids so
        far); ``a P`` by local id in ``weighted_miss``. Returns the lists (new ones if they
        grew) and their ends."""
        moved, moved_rest, nonzero, nonzero_p, log_value = lists
        count_moved, count_nonzero, pos, assigned = ends
        n = s.shape[0]
        k = choice.shape[0]
        rest[:] = 1.0
        first[:] = k
        cut = math.log(tiny)
        # Groups: rho_j = clip(c_r - sum_{i in r} s_i, 0, 1) scales each logit and move
        # (1 without groups, which leaves every product exact). rho >= 0, so a bound on
        # the gain still bounds the logit. Sums and rooms in the working dtype, as torch.
        rho = np.ones(n, np.float64)
        group_sum = np.zeros(capacity.shape[0], s.dtype)
        room_buf = np.empty(1, s.dtype)
        move_buf = np.empty(1, s.dtype)  # rounds rho (1 - s) to the working dtype
        # a_u P_u (P = 1 at s = 0) in the working dtype, as the torch path keeps P: the
        # gathers' random reads cost by footprint (float32 halves it).
        weighted_miss[:assigned] = local.weights[:assigned]
        gains = singleton.copy()  # upper bounds; exact where re-evaluated
        logits = np.empty(n, np.float64)  # bounded logits (exact where re-evaluated)
        candidates = np.empty(n, np.int64)
        expo = np.empty(n, np.float64)
        ratios = np.empty(n, np.float64)  # (1 - s') / (1 - s) of a step's moved factors
        # The undo log: per step, the coordinates whose factor moved (in order), and for
        # each the values of a P over its entries before it moved them.
        row_start = count_moved
        step_start = count_moved  # where the last step's moved coordinates start
        row_nonzero = count_nonzero
        rest_buf = np.empty(1, s.dtype)  # rounds 1 - s to the working dtype
        for t in range(k):
            if grouped:
                group_sum[:] = 0.0
                for j in range(n):
                    group_sum[groups[j]] += s[j]
                for j in range(n):
                    room_buf[0] = capacity[groups[j]] - group_sum[groups[j]]
                    rooms[t, j] = room_buf[0]
                    rho[j] = min(max(room_buf[0], 0.0), 1.0)
            stop = noise[t, n] / tau if has_noise else 0.0
            # Two plain loops, not one: the first vectorizes (the argmax's carried index
            # would keep a fused loop scalar), the same values in the same order.
            if has_noise:  # _logit written out: a call in the loop keeps it scalar
                for j in range(n):
                    logits[j] = (rho[j] * (gains[j] - penalty[j] * rest[j])
                                 + noise[t, j]) / tau
            elif t == 0 or grouped:
                for j in range(n):
                    logits[j] = rho[j] * (gains[j] - penalty[j] * rest[j]) / tau
            else:  # only the moved factors changed a logit since the last step
                for c in range(step_start, count_moved):
                    j = moved[c]
                    logits[j] = rho[j] * (gains[j] - penalty[j] * rest[j]) / tau
            best = -np.inf
            top = -1
            for j in range(n):
                if logits[j] > best:
                    best = logits[j]
                    top = j
            # An exact logit bounds the maximum from below; every bound under it by more
            # than -cut has p = 0, and the remaining ones are re-evaluated.
            high = stop
            if top >= 0:
                if not local.mapped[top]:
                    assigned = _localize(top, e_ptr, e_tgt, weights, local, weighted_miss,
                                         assigned)
                gains[top] = _gain(top, e_ptr, local.e_tgt, weighted_miss)
                logits[top] = _logit(gains[top], penalty[top], rest[top], rho[top], noise,
                                     has_noise, t, top, tau)
                high = max(high, logits[top])
            count = 0
            for j in range(n):  # branch-free: most coordinates fail the test
                candidates[count] = j
                count += logits[j] - high >= cut
            # Re-evaluate them, the bound checked again against the raised maximum: the
            # skipped ones (p = 0 too) leave the list.
            kept = 0
            for c in range(count):
                j = candidates[c]
                # The next row's index lines while this one is summed, if its bound passes
                # now (high only rises: one that fails now is skipped).
                if c + 1 < count and logits[candidates[c + 1]] - high >= cut:
                    ahead = candidates[c + 1]
                    prefetch_row(e_ptr, local.e_tgt if local.mapped[ahead] else e_tgt, ahead)
                if logits[j] - high < cut:
                    continue
                if j != top:
                    if not local.mapped[j]:
                        assigned = _localize(j, e_ptr, e_tgt, weights, local, weighted_miss,
                                             assigned)
                    gains[j] = _gain(j, e_ptr, local.e_tgt, weighted_miss)
                    logits[j] = _logit(gains[j], penalty[j], rest[j], rho[j], noise,
                                       has_noise, t, j, tau)
                    high = max(high, logits[j])
                candidates[kept] = j
                kept += 1
            count = kept
            # The softmax over the candidates and the stop logit; the rest are 0.
            total = math.exp(stop - high)
            for c in range(count):
                d = logits[candidates[c]] - high
                e = math.exp(d) if d >= cut else 0.0
                expo[c] = e if e >= tiny else 0.0
                total += expo[c]
            p_stop = math.exp(stop - high) / total
            stop_p[t] = p_stop if p_stop >= tiny else 0.0
            best_p = stop_p[t]
            choice[t] = n
            # The non-zero probabilities, listed in index order (rounded to the working
            # dtype in the list, as the torch path keeps them).
            nonzero = _grown(nonzero, count_nonzero, count_nonzero + count)
            nonzero_p = _grown(nonzero_p, count_nonzero, count_nonzero + count)
            step_nonzero = count_nonzero
            support = 0
            for c in range(count):
                j = candidates[c]
                p = expo[c] / total
                if p < tiny:
                    continue
                nonzero[count_nonzero] = j
                nonzero_p[count_nonzero] = p
                p_j = nonzero_p[count_nonzero]
                count_nonzero += 1
                if first[j] == k:
                    first[j] = t
                if grouped:  # the unscaled gain, for the backward's derivative in rho
                    dvals[t, j] = gains[j] - penalty[j] * rest[j]
                # argmax with torch's ties (the lowest index; the stop logit is last)
                if p_j > best_p or (p_j == best_p and choice[t] == n):
                    best_p = p_j
                    choice[t] = j
                candidates[support] = j
                support += 1
            nonzero_end[t] = count_nonzero - row_nonzero
            if hard:
                support = 0
                if choice[t] < n:
                    candidates[0] = choice[t]
                    support = 1
            # s' = s + q (1 - s); the factors that moved are listed first (with their
            # ratios), then update a P over their targets in that order.
            step_start = count_moved
            moved = _grown(moved, count_moved, count_moved + support)
            moved_rest = _grown(moved_rest, count_moved, count_moved + support)
            for c in range(support):
                j = candidates[c]
                old = rest[j]
                q = 1.0 if hard else nonzero_p[step_nonzero + c]
                move_buf[0] = rho[j] * old
                s[j] = s[j] + q * move_buf[0]
                rest_buf[0] = 1.0 - s[j]
                new = rest_buf[0]
                if new == old:
                    continue
                rest[j] = new
                moved[count_moved] = j
                moved_rest[count_moved] = old
                ratios[count_moved - step_start] = new / old  # old > 0: 0 cannot move
                count_moved += 1
            for c in range(step_start, count_moved):
                j = moved[c]
                if c + 1 < count_moved:  # every moved row was evaluated: it is local
                    prefetch_row(e_ptr, local.e_tgt, moved[c + 1])
                ratio = ratios[c - step_start]
                begin = e_ptr[j]
                width = np.int64(e_ptr[j + 1] - begin)
                log_value = _grown(log_value, pos, pos + width)
                entry = log_value[pos:pos + width]
                for e in range(width):
                    u = local.e_tgt[begin + np.uint64(e)]
                    value = weighted_miss[u]  # one load: the log may alias it for all numba knows
                    entry[e] = value
                    weighted_miss[u] = value * ratio
                pos += width
            moved_end[t] = count_moved - row_start
        return ((moved, moved_rest, nonzero, nonzero_p, log_value),
                (count_moved, count_nonzero, pos, assigned))

    @_jit_sums
    def _backward_kernel(e_ptr: Any, e_tgt: Any, target_of: Any, row_end: Any, m: int,
                         t_ptr: Any,
                         t_el: Any, weights: Any, penalty: Any, lam2: float, tau: float,
                         hard: bool, final_rest: Any, first: Any, choice: Any, moved: Any,
                         moved_rest: Any, moved_end: Any, nonzero: Any, nonzero_p: Any,
                         nonzero_end: Any, log_value: Any, final_miss: Any, grad: Any,
                         grouped: bool, groups: Any, n_groups: int, rooms: Any,
                         dvals: Any) -> Any:
        """One row's backward, in the forward's local target ids (``e_tgt``; the row's
        first ``m`` ids, ``target_of`` the layout's target of each, ``row_end`` one past
        each row's largest). Each step's ``1 - s``
        is rebuilt from the last one by undoing the moves, and its softmax spread from
        the step's non-zero list: both dense over ``n`` and reused, so the step's random
        reads of them stay in cache."""
        k = choice.shape[0]
        n = final_rest.shape[0]
        rest = final_rest.copy()  # 1 - s before the step being undone
        prob = np.zeros(n, final_rest.dtype)  # that step's softmax (0 off its support)
        # a P and dP side by side in the working dtype (miss[u, 0], miss[u, 1]): the
        # vector-Jacobian product reads both at random targets, its main cost, and a pair
        # shares one cache line (float64 pairs, or a step tag, cost more).
        miss = np.empty((m, 2), final_rest.dtype)
        for u in range(m):
            miss[u, 0] = final_miss[u]
            miss[u, 1] = 0.0
        gs = grad.astype(np.float64)  # the cotangent of s after the step being undone
        gw = np.zeros(n, np.float64)
        dz = np.zeros(n, np.float64)
        # V_t = coordinates in the softmax support of some step before t: the only ones
        # whose cotangent is read again (first[j]: the first step with p_j > 0, k if none).
        # The coordinates by first step, ties by index (a counting sort), and |V_t| =
        # reach[t], the number first supported before t.
        reach = np.zeros(k + 2, np.int64)
        for j in range(n):
            reach[first[j] + 1] += 1
        for t in range(k + 1):
            reach[t + 1] += reach[t]
        order = np.empty(n, np.int64)
        fill = reach.copy()
        for j in range(n):
            order[fill[first[j]]] = j
            fill[first[j]] += 1
        support = np.empty(n, np.int64)
        # Groups (solvers.dcsg._grouped_backward_block): dq = g' rho (1 - s), dd = rho dz
        # spreads over the targets, g_rho = (dz d + g' q (1 - s)) where 0 <= room <= 1, and
        # every coordinate's cotangent loses its group's sum of g_rho.
        rho = np.ones(n, np.float64)
        room_grad = np.zeros(n_groups, np.float64)
        pos = log_value.shape[0]
        for t in range(k - 1, -1, -1):
            start = moved_end[t - 1] if t > 0 else 0
            for c in range(moved_end[t] - 1, start - 1, -1):  # a P as it was at step t
                j = moved[c]
                if c > start:
                    prefetch_row(e_ptr, e_tgt, moved[c - 1])
                rest[j] = moved_rest[c]
                width = np.int64(e_ptr[j + 1] - e_ptr[j])
                pos -= width
                entry = log_value[pos:pos + width]
                begin = e_ptr[j]
                for e in range(width):
                    miss[e_tgt[begin + np.uint64(e)], 0] = entry[e]
            listed = nonzero_end[t - 1] if t > 0 else 0
            for c in range(listed, nonzero_end[t]):
                prob[nonzero[c]] = nonzero_p[c]
            if grouped:
                for c in range(reach[t + 1]):
                    j = order[c]
                    rho[j] = min(max(rooms[t, j], 0.0), 1.0)
            count = 0
            touched = 0  # entries of dP the scatter wrote
            written = 0  # one past the largest id among them (the hot rows' ids are low)
            dot = 0.0
            for c in range(reach[t + 1]):
                j = order[c]
                if prob[j] > 0:
                    support[count] = j
                    count += 1
                    if grouped:
                        dot += prob[j] * (gs[j] * rho[j] * rest[j])
                    else:
                        dot += prob[j] * (gs[j] * rest[j])
            # dz = p (dq - <p, dq>) / tau with dq = gs (1 - s); dP_u = sum_{j covers u} dz_j
            for c in range(count):
                j = support[c]
                if c + 1 < count:
                    prefetch_row(e_ptr, e_tgt, support[c + 1])
                if grouped:
                    dz[j] = prob[j] * (gs[j] * rho[j] * rest[j] - dot) / tau
                    if 0.0 <= rooms[t, j] <= 1.0:
                        q_j = (1.0 if choice[t] == j else 0.0) if hard else prob[j]
                        room_grad[groups[j]] += (dz[j] * dvals[t, j]
                                                 + gs[j] * q_j * rest[j])
                    dz[j] *= rho[j]  # dd: the gains enter the logit scaled by rho
                else:
                    dz[j] = prob[j] * (gs[j] * rest[j] - dot) / tau
                if dz[j] == 0.0:
                    continue
                touched += np.int64(e_ptr[j + 1] - e_ptr[j])
                written = max(written, row_end[j])
                step = dz[j]  # hoisted: stores into miss might alias dz for all numba knows
                for q in range(e_ptr[j], e_ptr[j + 1]):
                    miss[e_tgt[q], 1] += step
            # gs' = gs (1 - q) + vjp_gains(dz) + 2 lam w dz on V_t, with
            # vjp_l = -sum_{u in T_l} a_u dP_u prod_{i != l covers u} (1 - s_i).
            for c in range(reach[t]):
                j = order[c]
                if c + 1 < reach[t]:
                    prefetch_row(e_ptr, e_tgt, order[c + 1])
                rest_j = rest[j]
                acc = 0.0
                if rest_j > 0:
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        u = e_tgt[q]
                        acc += miss[u, 1] * miss[u, 0]
                    acc /= rest_j
                else:
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        u = e_tgt[q]
                        if miss[u, 1] == 0:
                            continue
                        target = target_of[u]
                        others = weights[target]
                        for r in range(t_ptr[target], t_ptr[target + np.uint64(1)]):
                            if t_el[r] != j:
                                others *= rest[t_el[r]]
                        acc += miss[u, 1] * others
                q_j = (1.0 if choice[t] == j else 0.0) if hard else prob[j]
                if grouped:
                    gs[j] = (gs[j] - gs[j] * q_j * rho[j] - acc + penalty[j] * dz[j]
                             - room_grad[groups[j]])
                else:
                    gs[j] = gs[j] - gs[j] * q_j - acc + penalty[j] * dz[j]
            # dP back to 0: one sequential sweep over the ids written when the scatter's
            # random writes would cost more (a random write costs about _SWEEP_PER_ENTRY
            # sequential ones).
            sweep = touched * _SWEEP_PER_ENTRY > written
            if sweep:
                for u in range(written):
                    miss[u, 1] = 0.0
            for c in range(count):
                j = support[c]
                gw[j] -= lam2 * dz[j] * rest[j]
                if grouped:
                    room_grad[groups[j]] = 0.0
                if dz[j] == 0.0:
                    continue
                dz[j] = 0.0
                if not sweep:
                    if c + 1 < count:
                        prefetch_row(e_ptr, e_tgt, support[c + 1])
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        miss[e_tgt[q], 1] = 0.0
            for c in range(listed, nonzero_end[t]):
                prob[nonzero[c]] = 0.0
        return gw

    @_jit
    def _forward_rows_kernel(e_ptr: Any, e_tgt: Any, weights: Any, singleton: Any,
                             costs: Any, lam2: float, noise: Any, has_noise: bool, tau: float,
                             hard: bool, tiny: float, s: Any, rest: Any, stop_p: Any,
                             first: Any, choice: Any, moved_end: Any, nonzero_end: Any,
                             weighted_miss: Any, grouped: bool, groups: Any, capacity: Any,
                             rooms: Any, dvals: Any) -> Any:
        """:func:`_forward_kernel` on every row of a batch, in one call (a call from
        Python costs more than a small row's work); the rows' tapes written one after the
        other into one set of lists, which grow by doubling (no per-row copy)."""
        rows, n = s.shape
        # each row's start in moved (and moved_rest), nonzero (and nonzero_p), log_value
        starts = np.zeros((3, rows + 1), np.int64)
        moved = np.empty(max(16, n), np.int64)
        moved_rest = np.empty(max(16, n), s.dtype)
        nonzero = np.empty(max(16, n), np.int64)
        nonzero_p = np.empty(max(16, n), s.dtype)
        m = weights.shape[0]
        max_width = 0
        for j in range(n):
            max_width = max(max_width, np.int64(e_ptr[j + 1] - e_ptr[j]))
        # Local target ids in the order the rows first read them: the targets of the rows
        # a call evaluates (its few high-gain ones) sit together, so their a P and dP share
        # cache lines (ids are labels: every sum runs over the same entries in the same
        # order). The batch's rows share one numbering.
        local = Local(np.empty_like(e_tgt), np.full(m, m, e_tgt.dtype),
                      np.empty(m, e_tgt.dtype), np.empty(m, s.dtype), np.zeros(n, np.bool_),
                      np.zeros(n, np.int64), np.empty(max_width, np.int64))
        row_targets = np.zeros(rows, np.int64)
        # Room for two passes of entries up front: a regrowth copies the whole log (B3's
        # instance logs 1.26 passes per row; pages never written cost nothing).
        log_value = np.empty(max(64, 2 * e_tgt.shape[0]), s.dtype)
        lists = (moved, moved_rest, nonzero, nonzero_p, log_value)
        ends = (0, 0, 0, 0)  # moved, nonzero, log entries, local ids assigned
        for r in range(rows):
            row_noise = noise[r] if has_noise else noise[0]
            lists, ends = _forward_kernel(
                e_ptr, e_tgt, weights, singleton, _penalty(costs[r], lam2), row_noise,
                has_noise, tau,
                hard, tiny, s[r], rest[r], stop_p[r], first[r], choice[r], moved_end[r],
                nonzero_end[r], grouped, groups, capacity, rooms[r], dvals[r],
                weighted_miss[r], lists, ends, local)
            row_targets[r] = ends[3]
            starts[0, r + 1] = ends[0]
            starts[1, r + 1] = ends[1]
            starts[2, r + 1] = ends[2]
        moved, moved_rest, nonzero, nonzero_p, log_value = lists
        return (moved[:ends[0]], moved_rest[:ends[0]], nonzero[:ends[1]], nonzero_p[:ends[1]],
                log_value[:ends[2]], starts, local.e_tgt, local.target_of, local.row_end,
                row_targets)

    @_jit
    def _backward_rows_kernel(e_ptr: Any, e_tgt: Any, target_of: Any, row_end: Any,
                              row_targets: Any, t_ptr: Any, t_el: Any, weights: Any,
                              costs: Any, lam2: float, tau: float, hard: bool,
                              final_rest: Any, first: Any, choice: Any, moved: Any,
                              moved_rest: Any, moved_end: Any, nonzero: Any, nonzero_p: Any,
                              nonzero_end: Any, log_value: Any, starts: Any, final_miss: Any,
                              grad: Any, grouped: bool, groups: Any, n_groups: int,
                              rooms: Any, dvals: Any) -> Any:
        """:func:`_backward_kernel` on every row of a batch, in one call."""
        gw = np.empty(grad.shape, np.float64)
        for r in range(grad.shape[0]):
            mv = slice(starts[0, r], starts[0, r + 1])
            nz = slice(starts[1, r], starts[1, r + 1])
            gw[r] = _backward_kernel(
                e_ptr, e_tgt, target_of, row_end, row_targets[r], t_ptr, t_el, weights,
                _penalty(costs[r], lam2),
                lam2, tau, hard, final_rest[r], first[r], choice[r], moved[mv],
                moved_rest[mv], moved_end[r], nonzero[nz], nonzero_p[nz], nonzero_end[r],
                log_value[starts[2, r]:starts[2, r + 1]], final_miss[r], grad[r], grouped,
                groups, n_groups, rooms[r], dvals[r])
        return gw


def _check(w: torch.Tensor) -> None:
    if w.device.type != "cpu" or w.dtype not in DTYPES:
        raise ValueError(f"w: the fused kernels need a float32 or float64 CPU tensor, got "
                         f"{w.dtype} on {w.device}")


def fused_forward(layout: CoverageLayout, w: torch.Tensor, lam: float, k: int, tau: float,
                  hard: bool, noise: torch.Tensor | None, partition: Partition | None = None
                  ) -> tuple[torch.Tensor, FusedTape]:
    """D-CSG's ``s_k`` for the rows of ``w`` (shape ``(R, n)``) and their tape.

    ``noise``: ``(R, k, n + 1)`` Gumbel noise of the steps' logits, or ``None``.
    ``partition``: the problem's groups (each step scaled by its group's room, as
    :func:`solvers.dcsg._grouped_step_in_place`), or ``None``.
    """
    _check(w)
    rows, n = w.shape
    dtype = w.dtype
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    costs = w.detach().contiguous().numpy()
    s = np.zeros((rows, n), np_dtype)
    rest = np.empty((rows, n), np_dtype)  # 1 - s
    first = np.empty((rows, n), np.int64)
    stop_p = np.empty((rows, k), np_dtype)
    choice = np.empty((rows, k), np.int64)
    moved_end = np.empty((rows, k), np.int64)
    nonzero_end = np.empty((rows, k), np.int64)
    miss = np.empty((rows, layout.weights.shape[0]), np_dtype)
    noise_np = (np.zeros((1, 0, 0)) if noise is None
                else noise.detach().to(torch.float64).reshape(rows, k, n + 1).numpy())
    tiny = float(torch.finfo(dtype).tiny)
    grouped = partition is not None
    given = partition or _NO_GROUPS
    per_step = (rows, k, n) if grouped else (rows, 0, 0)
    rooms = np.zeros(per_step, np_dtype)
    dvals = np.zeros(per_step, np_dtype)
    (moved, moved_rest, nonzero, nonzero_p, log_value, starts, local_tgt, target_of, row_end,
     row_targets) = _forward_rows_kernel(
        layout.e_ptr, layout.e_tgt, layout.weights, layout.singleton, costs, 2.0 * lam,
        noise_np,
        noise is not None, float(tau), bool(hard), tiny, s, rest, stop_p, first, choice,
        moved_end, nonzero_end, miss, grouped, given.groups, given.capacity.astype(np_dtype),
        rooms, dvals)
    tape = FusedTape(rest, first, choice, stop_p, moved, moved_rest, moved_end, nonzero,
                     nonzero_p, nonzero_end, log_value, starts, miss, local_tgt, target_of,
                     row_end, row_targets, rooms, dvals, partition)
    return torch.from_numpy(s), tape


def fused_backward(layout: CoverageLayout, w: torch.Tensor, lam: float, tau: float,
                   hard: bool, tape: FusedTape, grad: torch.Tensor) -> torch.Tensor:
    """The gradient with respect to the rows ``w`` (``(R, n)``) given the cotangent
    ``grad`` of their ``s_k`` (the groups, if any, are the tape's)."""
    grouped = tape.partition is not None
    partition = tape.partition or _NO_GROUPS
    gw = _backward_rows_kernel(
        layout.e_ptr, tape.local_tgt, tape.target_of, tape.row_end, tape.row_targets,
        layout.t_ptr, layout.t_el, layout.weights, w.detach().contiguous().numpy(),
        2.0 * lam, float(tau), bool(hard), tape.rest, tape.first, tape.choice, tape.moved,
        tape.moved_rest, tape.moved_end, tape.nonzero, tape.nonzero_p, tape.nonzero_end,
        tape.log_value, tape.starts, tape.weighted_miss, grad.detach().contiguous().numpy(),
        grouped, partition.groups, partition.size, tape.rooms, tape.dvals)
    return torch.from_numpy(gw).to(w.dtype)
