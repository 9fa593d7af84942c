"""The forward of the compiled D-CSG kernels (:mod:`solvers.dcsg_fused`): one row's ``k``
steps (:func:`_forward_kernel`) and a batch of rows in one call
(:func:`_forward_rows_kernel`), which record the tape the backward
(:mod:`solvers._dcsg_backward`) reads, and the local target ids (:class:`Local`) both use.

The mechanisms (moved factors updated in place with an undo log, the lazy bound, local
ids) and the reference are described in :mod:`solvers.dcsg_fused`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from solvers._prefetch import prefetch_row

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
    numba = None

__all__ = ["Local", "list_lengths", "new_local"]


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


def list_lengths(n: int, nnz: int) -> tuple[int, int]:
    """The tape lists' starting lengths for ``n`` elements and ``nnz`` incidences: the
    per-step lists (``moved``, ``nonzero`` and their values) ``n``, the undo log two passes
    of entries (a regrowth copies it; B3's instance logs 1.26 passes per row). All grow by
    doubling from there."""
    return max(16, n), max(64, 2 * nnz)


def new_local(e_ptr: np.ndarray, e_tgt: np.ndarray, targets: int, dtype: Any) -> Local:
    """An empty numbering (no id assigned) for a layout with these rows and ``targets``
    covered targets, its weights in ``dtype``.

    Local ids follow the order in which rows are first read: the targets of the rows a
    call evaluates (its few high-gain ones) sit together, so their ``a P`` and ``dP``
    share cache lines. Ids are labels: every sum runs over the same entries in the same
    order, whichever numbering a call gets."""
    return _new_local(e_ptr, e_tgt, targets, np.empty(0, dtype))


if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)
    _list_lengths = _jit(list_lengths)
    # Sums may be reordered (vectorized gathers); nothing else is relaxed (_evaluate).
    _jit_sums = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})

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
    def _new_local(e_ptr: Any, e_tgt: Any, targets: int, like: Any) -> Local:
        """:func:`new_local`, its weights in ``like``'s dtype."""
        n = e_ptr.shape[0] - 1
        widest = 0
        for j in range(n):
            widest = max(widest, np.int64(e_ptr[j + 1] - e_ptr[j]))
        return Local(np.empty_like(e_tgt), np.full(targets, targets, e_tgt.dtype),
                     np.empty(targets, e_tgt.dtype), np.empty(targets, like.dtype),
                     np.zeros(n, np.bool_), np.zeros(n, np.int64), np.empty(widest, np.int64))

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
    def _logit(gain: float, penalty: float, rest: float, rho: float, noise: float,
               has_noise: bool, tau: float) -> float:
        """``(rho_j (gain - 2 lam w_j (1 - s_j)) + G_tj) / tau`` (``rho_j = 1`` without
        groups: the product is exact, so the logit is bitwise the ungrouped one). Scalars
        only: it is called per evaluated row, and passing an array costs more."""
        z = rho * (gain - penalty * rest)
        if has_noise:
            z += noise
        return z / tau

    @_jit_sums
    def _evaluate(candidates: Any, count: int, high: float, cut: float, e_ptr: Any,
                  e_tgt: Any, weights: Any, local: Local, weighted_miss: Any, gains: Any,
                  logits: Any, exact: Any, penalty: Any, rest: Any, rho: Any, noise: Any,
                  has_noise: bool, t: int, tau: float, prefetch: bool,
                  assigned: int) -> tuple[float, int]:
        """The gains and logits of the listed stale rows (``candidates[:count]``), in list
        order, each bound tested against the maximum exact logit so far (``high``, raised as
        they are evaluated; one under it by more than ``-cut`` has ``p = 0``). Returns the
        maximum and the local ids assigned.

        One call per step, the sum written out here: a call per row (three arrays passed)
        cost more than a short row's sum (26 against 10 ns per row of 10 entries). Sums may
        be reordered (this function's flags: vectorized gathers); the logit
        (:func:`_logit`) and every comparison are exact."""
        for c in range(count):
            j = candidates[c]
            # The next row's index lines while this one is summed, if its bound passes
            # now (high only rises: one that fails now is skipped).
            if prefetch and c + 1 < count and logits[candidates[c + 1]] - high >= cut:
                ahead = candidates[c + 1]
                prefetch_row(e_ptr, local.e_tgt if local.mapped[ahead] else e_tgt, ahead)
            if logits[j] - high < cut:
                continue
            if not local.mapped[j]:
                assigned = _localize(j, e_ptr, e_tgt, weights, local, weighted_miss, assigned)
            acc = 0.0
            for q in range(e_ptr[j], e_ptr[j + 1]):
                acc += weighted_miss[local.e_tgt[q]]
            gains[j] = acc
            logits[j] = _logit(acc, penalty[j], rest[j], rho[j],
                               noise[t, j] if has_noise else 0.0, has_noise, tau)
            exact[j] = True
            high = max(high, logits[j])
        return high, assigned

    @_jit
    def _forward_kernel(e_ptr: Any, e_tgt: Any, weights: Any, singleton: Any, penalty: Any,
                        noise: Any, has_noise: bool, tau: float, hard: bool, tiny: float,
                        s: Any, rest: Any, stop_p: Any, first: Any, choice: Any,
                        moved_end: Any, nonzero_end: Any, grouped: bool, groups: Any,
                        capacity: Any, rooms: Any, dvals: Any, weighted_miss: Any,
                        lists: Any, ends: Any, local: Local, prefetch: bool, t_ptr: Any,
                        t_el: Any, reach: Any) -> Any:
        """One row's ``k`` steps from ``s = 0`` (``rest = 1 - s`` kept beside it); its
        tape appended to the batch's ``lists`` (``moved``, ``moved_rest``, ``nonzero``,
        ``nonzero_p``, ``log_value``, each doubled when full) after their ``ends``, its
        rows given local target ids as it first reads them (``local``; ``ends[3]`` ids so
        far); ``a P`` by local id in ``weighted_miss``. Returns the lists (new ones if they
        grew) and their ends.

        A gain stays exact until one of its targets' ``a P`` changes: ``exact[j]`` says
        ``gains[j]`` was evaluated since, and such a gain is reused, not summed again (the
        same entries in the same order give bitwise the same value). After a step the rows
        over the moved factors' targets (``t_el``; ``reach`` entries per moved row) lose
        the mark, where that costs less than the reuse it keeps; otherwise every mark is
        dropped."""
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
        exact = np.zeros(n, np.bool_)  # gains[j] evaluated since its targets last changed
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
            # Exact gains cost nothing: the largest exact logit raises the bound before any
            # stale one is tested (fewer pass), in the argmax's pass.
            known = -np.inf
            for j in range(n):
                if logits[j] > best:
                    best = logits[j]
                    top = j
                known = max(known, logits[j] if exact[j] else -np.inf)
            # An exact logit bounds the maximum from below; every bound under it by more
            # than -cut has p = 0, and the remaining ones are re-evaluated.
            high = stop
            if top >= 0:
                if not exact[top]:  # evaluated whatever its bound (high = -inf)
                    candidates[0] = top
                    _, assigned = _evaluate(
                        candidates, 1, -np.inf, cut, e_ptr, e_tgt, weights, local,
                        weighted_miss, gains, logits, exact, penalty, rest, rho, noise,
                        has_noise, t, tau, False, assigned)
                high = max(high, logits[top])
            high = max(high, known)
            count = 0  # the stale ones listed for evaluation
            for j in range(n):  # branch-free: most coordinates fail the test
                candidates[count] = j
                count += (logits[j] - high >= cut) > exact[j]
            # Re-evaluate them, the bound checked again against the raised maximum: the
            # skipped ones have p = 0 too.
            high, assigned = _evaluate(
                candidates, count, high, cut, e_ptr, e_tgt, weights, local, weighted_miss,
                gains, logits, exact, penalty, rest, rho, noise, has_noise, t, tau, prefetch,
                assigned)
            # Every logit within -cut of the maximum is exact now (a stale bound that
            # high - cut, which only rose, did not reject was evaluated): list them.
            count = 0
            for j in range(n):
                candidates[count] = j
                count += logits[j] - high >= cut
            listed = 0  # their entries: what the next step may reuse
            for c in range(count):
                listed += np.int64(e_ptr[candidates[c] + 1] - e_ptr[candidates[c]])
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
            logged = 0  # the step's log entries: room for them made once
            for c in range(step_start, count_moved):
                logged += np.int64(e_ptr[moved[c] + 1] - e_ptr[moved[c]])
            log_value = _grown(log_value, pos, pos + logged)
            for c in range(step_start, count_moved):
                j = moved[c]
                if prefetch and c + 1 < count_moved:  # every moved row was evaluated: local
                    prefetch_row(e_ptr, local.e_tgt, moved[c + 1])
                ratio = ratios[c - step_start]
                begin = e_ptr[j]
                width = np.int64(e_ptr[j + 1] - begin)
                entry = log_value[pos:pos + width]
                for e in range(width):
                    u = local.e_tgt[begin + np.uint64(e)]
                    value = weighted_miss[u]  # one load: the log may alias it for all numba knows
                    entry[e] = value
                    weighted_miss[u] = value * ratio
                pos += width
            # The gains over the moved targets are stale now. Marking them costs the
            # moved rows' reach (stale entries of t_el); it saves the listed rows that no
            # mark reaches, about listed (1 - stale / n) entries. Where that is less (wide,
            # dense steps: most gains go stale anyway), every mark is dropped (O(n)).
            stale = 0
            for c in range(step_start, count_moved):
                stale += reach[moved[c]]
            if stale * n <= listed * (n - stale):
                for c in range(step_start, count_moved):
                    j = moved[c]
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        u = e_tgt[q]
                        for r in range(t_ptr[u], t_ptr[u + np.uint64(1)]):
                            exact[t_el[r]] = False
            elif count_moved > step_start:
                exact[:] = False
            moved_end[t] = count_moved - row_start
        return ((moved, moved_rest, nonzero, nonzero_p, log_value),
                (count_moved, count_nonzero, pos, assigned))

    @_jit
    def _forward_rows_kernel(e_ptr: Any, e_tgt: Any, weights: Any, singleton: Any,
                             costs: Any, lam2: float, noise: Any, has_noise: bool, tau: float,
                             hard: bool, tiny: float, s: Any, rest: Any, stop_p: Any,
                             first: Any, choice: Any, moved_end: Any, nonzero_end: Any,
                             weighted_miss: Any, grouped: bool, groups: Any, capacity: Any,
                             rooms: Any, dvals: Any, prefetch: bool, t_ptr: Any,
                             t_el: Any, reach: Any, lists: Any, local: Local,
                             assigned: int) -> Any:
        """:func:`_forward_kernel` on every row of a batch, in one call (a call from
        Python costs more than a small row's work); the rows' tapes written one after the
        other into one set of ``lists`` (``moved``, ``moved_rest``, ``nonzero``,
        ``nonzero_p``, ``log_value``, given by the caller, each at least 16 long), which
        grow by doubling (no per-row copy). ``local``: the numbering, ``assigned`` ids
        taken so far (:func:`new_local`); the rows it has not mapped yet get ids as they
        are first read, and all rows of the batch share it. Returns the lists (grown or
        not), their lengths and the ids assigned."""
        rows = s.shape[0]
        # each row's start in moved (and moved_rest), nonzero (and nonzero_p), log_value
        starts = np.zeros((3, rows + 1), np.int64)
        row_targets = np.zeros(rows, np.int64)
        ends = (0, 0, 0, assigned)  # moved, nonzero, log entries, local ids assigned
        for r in range(rows):
            row_noise = noise[r] if has_noise else noise[0]
            lists, ends = _forward_kernel(
                e_ptr, e_tgt, weights, singleton, _penalty(costs[r], lam2), row_noise,
                has_noise, tau,
                hard, tiny, s[r], rest[r], stop_p[r], first[r], choice[r], moved_end[r],
                nonzero_end[r], grouped, groups, capacity, rooms[r], dvals[r],
                weighted_miss[r], lists, ends, local, prefetch, t_ptr, t_el, reach)
            row_targets[r] = ends[3]
            starts[0, r + 1] = ends[0]
            starts[1, r + 1] = ends[1]
            starts[2, r + 1] = ends[2]
        return lists, ends, starts, row_targets

    @_jit
    def _forward_rows_fresh(e_ptr: Any, e_tgt: Any, weights: Any, singleton: Any,
                            costs: Any, lam2: float, noise: Any, has_noise: bool, tau: float,
                            hard: bool, tiny: float, s: Any, rest: Any, stop_p: Any,
                            first: Any, choice: Any, moved_end: Any, nonzero_end: Any,
                            weighted_miss: Any, grouped: bool, groups: Any, capacity: Any,
                            rooms: Any, dvals: Any, prefetch: bool, t_ptr: Any,
                            t_el: Any, reach: Any) -> Any:
        """:func:`_forward_rows_kernel` with its lists and a fresh numbering made here: a
        small call's twelve arrays unboxed from Python cost more (about 20 us) than
        allocating them. Returns the lists cut to their lengths, the starts, the rows in
        local ids, each id's target, each row's id end and the ids per row."""
        local = _new_local(e_ptr, e_tgt, weights.shape[0], s)
        steps, log = _list_lengths(e_ptr.shape[0] - 1, e_tgt.shape[0])
        lists = (np.empty(steps, np.int64), np.empty(steps, s.dtype), np.empty(steps, np.int64),
                 np.empty(steps, s.dtype), np.empty(log, s.dtype))
        lists, ends, starts, row_targets = _forward_rows_kernel(
            e_ptr, e_tgt, weights, singleton, costs, lam2, noise, has_noise, tau, hard, tiny,
            s, rest, stop_p, first, choice, moved_end, nonzero_end, weighted_miss, grouped,
            groups, capacity, rooms, dvals, prefetch, t_ptr, t_el, reach, lists, local, 0)
        moved, moved_rest, nonzero, nonzero_p, log_value = lists
        return (moved[:ends[0]], moved_rest[:ends[0]], nonzero[:ends[1]], nonzero_p[:ends[1]],
                log_value[:ends[2]], starts, local.e_tgt, local.target_of, local.row_end,
                row_targets)
