"""The backward of the compiled D-CSG kernels (:mod:`solvers.dcsg_fused`): one row's
vector-Jacobian product through its ``k`` steps (:func:`_backward_kernel`), read from the
tape of :mod:`solvers._dcsg_forward`, and a batch of rows in one call
(:func:`_backward_rows_kernel`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from solvers._prefetch import prefetch as prefetch_line
from solvers._prefetch import prefetch_row

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
    numba = None

__all__: list[str] = []

# Clearing dP by one sequential sweep over its m targets costs about as much as this many
# of the scatter's random writes (B3, 10^6 entries: 0.27 against 1.56 ns per entry).
_SWEEP_PER_ENTRY = 6
# The undo log is read backwards, a row's entries at a time, in an order the hardware
# prefetcher does not follow: each row asks for the lines this many entries below it,
# about ten rows of the flat-gain instance ahead (the log, 30 MB there, is in memory by
# the time the backward reads it).
_LOG_AHEAD = 1024

if numba is not None:
    from solvers._dcsg_forward import _jit, _jit_sums, _penalty

    @_jit_sums
    def _backward_kernel(e_ptr: Any, e_tgt: Any, target_of: Any, row_end: Any, m: int,
                         t_ptr: Any,
                         t_el: Any, weights: Any, penalty: Any, lam2: float, tau: float,
                         hard: bool, final_rest: Any, first: Any, choice: Any, moved: Any,
                         moved_rest: Any, moved_end: Any, nonzero: Any, nonzero_p: Any,
                         nonzero_end: Any, log_value: Any, final_miss: Any, grad: Any,
                         grouped: bool, groups: Any, n_groups: int, rooms: Any,
                         dvals: Any, prefetch: bool) -> Any:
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
        # a P, dP and their product y = a P dP by local id, each its own array in the
        # working dtype: the scatter writes only dP and the vector-Jacobian product reads
        # only y at random targets, so each walk's random accesses stay within one array
        # the size of a core's L2 at m' = 10^5 (a P and dP side by side, as pairs, cost
        # 1.26x for the scatter and 1.6x for the read on B3's flat-gain instance).
        weighted = final_miss[:m].copy()
        dp = np.zeros(m, final_rest.dtype)
        y = np.zeros(m, final_rest.dtype)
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
                if prefetch and c > start:
                    prefetch_row(e_ptr, e_tgt, moved[c - 1])
                rest[j] = moved_rest[c]
                width = np.int64(e_ptr[j + 1] - e_ptr[j])
                pos -= width
                if prefetch:  # the log's lines _LOG_AHEAD entries below, read soon
                    for q in range(max(pos - _LOG_AHEAD, 0), max(pos - _LOG_AHEAD + width, 0),
                                   64 // log_value.itemsize):
                        prefetch_line(log_value, q)
                entry = log_value[pos:pos + width]
                begin = e_ptr[j]
                for e in range(width):
                    weighted[e_tgt[begin + np.uint64(e)]] = entry[e]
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
                if prefetch and c + 1 < count:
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
                step = dz[j]  # hoisted: stores into dp might alias dz for all numba knows
                for q in range(e_ptr[j], e_ptr[j + 1]):
                    dp[e_tgt[q]] += step
            # y = a P dP over the ids written, by one sequential sweep where the scatter's
            # random writes would cost more (as the clearing below); else the product is
            # taken entry by entry in the read.
            sweep = touched * _SWEEP_PER_ENTRY > written
            if sweep:
                for u in range(written):
                    y[u] = dp[u] * weighted[u]
            # gs' = gs (1 - q) + vjp_gains(dz) + 2 lam w dz on V_t, with
            # vjp_l = -sum_{u in T_l} a_u dP_u prod_{i != l covers u} (1 - s_i).
            for c in range(reach[t]):
                j = order[c]
                if prefetch and c + 1 < reach[t]:
                    prefetch_row(e_ptr, e_tgt, order[c + 1])
                rest_j = rest[j]
                acc = 0.0
                if rest_j > 0 and sweep:
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        acc += y[e_tgt[q]]
                    acc /= rest_j
                elif rest_j > 0:
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        u = e_tgt[q]
                        acc += dp[u] * weighted[u]
                    acc /= rest_j
                else:
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        u = e_tgt[q]
                        if dp[u] == 0:
                            continue
                        target = target_of[u]
                        others = weights[target]
                        for r in range(t_ptr[target], t_ptr[target + np.uint64(1)]):
                            if t_el[r] != j:
                                others *= rest[t_el[r]]
                        acc += dp[u] * others
                q_j = (1.0 if choice[t] == j else 0.0) if hard else prob[j]
                if grouped:
                    gs[j] = (gs[j] - gs[j] * q_j * rho[j] - acc + penalty[j] * dz[j]
                             - room_grad[groups[j]])
                else:
                    gs[j] = gs[j] - gs[j] * q_j - acc + penalty[j] * dz[j]
            # dP (and y) back to 0: one sequential sweep over the ids written when the
            # scatter's random writes would cost more (a random write costs about
            # _SWEEP_PER_ENTRY sequential ones).
            if sweep:
                for u in range(written):
                    dp[u] = 0.0
                    y[u] = 0.0
            for c in range(count):
                j = support[c]
                gw[j] -= lam2 * dz[j] * rest[j]
                if grouped:
                    room_grad[groups[j]] = 0.0
                if dz[j] == 0.0:
                    continue
                dz[j] = 0.0
                if not sweep:
                    if prefetch and c + 1 < count:
                        prefetch_row(e_ptr, e_tgt, support[c + 1])
                    for q in range(e_ptr[j], e_ptr[j + 1]):
                        dp[e_tgt[q]] = 0.0
            for c in range(listed, nonzero_end[t]):
                prob[nonzero[c]] = 0.0
        return gw

    @_jit
    def _backward_rows_kernel(e_ptr: Any, e_tgt: Any, target_of: Any, row_end: Any,
                              row_targets: Any, t_ptr: Any, t_el: Any, weights: Any,
                              costs: Any, lam2: float, tau: float, hard: bool,
                              final_rest: Any, first: Any, choice: Any, moved: Any,
                              moved_rest: Any, moved_end: Any, nonzero: Any, nonzero_p: Any,
                              nonzero_end: Any, log_value: Any, starts: Any, final_miss: Any,
                              grad: Any, grouped: bool, groups: Any, n_groups: int,
                              rooms: Any, dvals: Any, prefetch: bool) -> Any:
        """:func:`_backward_kernel` on every row of a batch, in one call; the gradient in
        the working dtype (each float64 sum rounded once, as torch's cast would)."""
        gw = np.empty(grad.shape, final_rest.dtype)
        for r in range(grad.shape[0]):
            mv = slice(starts[0, r], starts[0, r + 1])
            nz = slice(starts[1, r], starts[1, r + 1])
            gw[r] = _backward_kernel(
                e_ptr, e_tgt, target_of, row_end, row_targets[r], t_ptr, t_el, weights,
                _penalty(costs[r], lam2),
                lam2, tau, hard, final_rest[r], first[r], choice[r], moved[mv],
                moved_rest[mv], moved_end[r], nonzero[nz], nonzero_p[nz], nonzero_end[r],
                log_value[starts[2, r]:starts[2, r + 1]], final_miss[r], grad[r], grouped,
                groups, n_groups, rooms[r], dvals[r], prefetch)
        return gw
