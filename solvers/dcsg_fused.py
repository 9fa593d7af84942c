"""Fused D-CSG for weighted coverage on CPU: each row's ``k`` steps, forward and
backward, in one compiled loop (numba) that touches only what a step changes.

The torch path (:mod:`solvers.dcsg`) pays four sparse products over every incidence per
step. Four facts about D-CSG on coverage let a step skip most of them, with the same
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
* **A gain stays exact until a move reaches its targets.** After a step the coordinates
  over the moved factors' targets lose their mark (``t_el``; ``CoverageLayout.reach``
  entries per moved coordinate), and a marked gain is reused, not summed again. Where the
  marks would cost more than the reuse they keep, every mark is dropped.
* **The backward needs few coordinates.** A step's cotangent lives on its softmax
  support, and the gradient with respect to ``s`` before step ``t`` is read later only on
  the supports of the steps before ``t``: its vector-Jacobian product is evaluated there.

What remains is random access to ``a P`` and ``dP`` at the targets of a few high-gain
rows, evaluated again and again. Targets get local ids in the order rows are first read
(:class:`Local`), so those rows' targets share cache lines; the numbering is kept per
layout and extended by later calls (mapping a row costs a random pass over it: 16% of a
B3 forward). Ids are labels: every sum runs over the same entries in the same order, so
results do not change.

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

import contextlib
import os
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from relax._kernels import workspace
from relax.coverage import CoverageLayout
from solvers._dcsg_forward import Local, list_lengths, new_local

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the torch path remains
    numba = None

if numba is not None:
    from solvers._dcsg_backward import _backward_rows_kernel
    from solvers._dcsg_forward import _forward_rows_fresh, _forward_rows_kernel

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
    :meth:`probs` give the dense per-step arrays.

    Above ``relax._kernels.workspace.LENT_MIN_BYTES`` the lists and ``weighted_miss`` are
    views of lent buffers, which return to the pool when the tape is freed: copy what you
    keep beyond the tape."""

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


_LENT = ("dcsg moved", "dcsg moved_rest", "dcsg nonzero", "dcsg nonzero_p",
         "dcsg log_value", "dcsg weighted_miss")
_NO_GROUPS = Partition(np.zeros(0, np.int64), np.zeros(0, np.float64))
_NO_NOISE = np.zeros((1, 0, 0))  # never read (has_noise False); the kernels' type
_TINY = {dtype: float(torch.finfo(dtype).tiny) for dtype in DTYPES}


@dataclass
class _Numbering:
    """Local target ids kept across calls on one layout (per working dtype): a call maps
    only the rows no call has read before, and the numbering only grows (ids already
    given and mapped rows never change), so a live tape's ids stay valid. One call at a
    time extends it (``lock``)."""

    local: Local
    assigned: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


# Per (id(layout), dtype), one numbering per call running at the same time (calls from
# several Python threads: the kernels release the GIL), at most KEPT_NUMBERINGS.
_NUMBERINGS: dict[tuple[int, str], list[_Numbering]] = {}
_NUMBERINGS_LOCK = threading.Lock()
KEPT_NUMBERINGS = max(2, os.cpu_count() or 1)


@contextlib.contextmanager
def _numbered(layout: CoverageLayout, dtype: Any) -> Iterator[_Numbering]:
    """A numbering for one call: a kept one of ``layout``'s that no other call holds
    (made on first need, dropped with the layout), else, past :data:`KEPT_NUMBERINGS`
    concurrent calls, a fresh one of its own."""
    key = (id(layout), np.dtype(dtype).str)
    with _NUMBERINGS_LOCK:
        kept = _NUMBERINGS.get(key)
        if kept is None:
            kept = _NUMBERINGS[key] = []
            weakref.finalize(layout, _NUMBERINGS.pop, key, None)
        numbering = next((x for x in kept if x.lock.acquire(blocking=False)), None)
        if numbering is None and len(kept) < KEPT_NUMBERINGS:
            numbering = _Numbering(new_local(layout.e_ptr, layout.e_tgt,
                                             layout.weights.shape[0], dtype))
            numbering.lock.acquire()
            kept.append(numbering)
    if numbering is None:
        yield _Numbering(new_local(layout.e_ptr, layout.e_tgt, layout.weights.shape[0],
                                   dtype))
        return
    try:
        yield numbering
    finally:
        numbering.lock.release()


def _check(w: torch.Tensor) -> None:
    if w.device.type != "cpu" or w.dtype not in DTYPES:
        raise ValueError(f"w: the fused kernels need a float32 or float64 CPU tensor, got "
                         f"{w.dtype} on {w.device}")


def fused_forward(layout: CoverageLayout, w: torch.Tensor, lam: float, k: int, tau: float,
                  hard: bool, noise: torch.Tensor | None, partition: Partition | None = None,
                  prefetch: bool = True) -> tuple[torch.Tensor, FusedTape]:
    """D-CSG's ``s_k`` for the rows of ``w`` (shape ``(R, n)``) and their tape.

    ``noise``: ``(R, k, n + 1)`` Gumbel noise of the steps' logits, or ``None``.
    ``partition``: the problem's groups (each step scaled by its group's room, as
    :func:`solvers.dcsg._grouped_step_in_place`), or ``None``.
    ``prefetch``: ask for each next row's index lines ahead of its walk
    (:mod:`solvers._prefetch`; ``tuning.prefetch_min_entries`` says where that pays). It
    changes no value.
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
    noise_np = (_NO_NOISE if noise is None
                else noise.detach().to(torch.float64).reshape(rows, k, n + 1).numpy())
    tiny = _TINY[dtype]
    grouped = partition is not None
    given = partition or _NO_GROUPS
    per_step = (rows, k, n) if grouped else (rows, 0, 0)
    rooms = np.zeros(per_step, np_dtype)
    dvals = np.zeros(per_step, np_dtype)
    targets = layout.weights.shape[0]
    steps, log = list_lengths(n, layout.e_tgt.shape[0])
    head = (layout.e_ptr, layout.e_tgt, layout.weights, layout.singleton, costs, 2.0 * lam,
            noise_np, noise is not None, float(tau), bool(hard), tiny, s, rest, stop_p, first,
            choice, moved_end, nonzero_end)
    tail = (grouped, given.groups, given.capacity.astype(np_dtype), rooms, dvals,
            bool(prefetch), layout.t_ptr, layout.t_el, layout.reach)
    if max(log, rows * targets) * np.dtype(np_dtype).itemsize < workspace.LENT_MIN_BYTES:
        # A small call: its lists and a fresh numbering made in the kernel (unboxing them
        # from Python would cost more than the call's work), no pool, no kept numbering.
        miss = np.empty((rows, targets), np_dtype)
        (moved, moved_rest, nonzero, nonzero_p, log_value, starts, local_tgt, target_of,
         row_end, row_targets) = _forward_rows_fresh(*head, miss, *tail)
        tape = FusedTape(rest, first, choice, stop_p, moved, moved_rest, moved_end, nonzero,
                         nonzero_p, nonzero_end, log_value, starts, miss, local_tgt,
                         target_of, row_end, row_targets, rooms, dvals, partition)
        return torch.from_numpy(s), tape
    # The tape's lists and a P in lent buffers (relax._kernels.workspace): fresh ones
    # of this size are mapped per call, and their page faults cost up to a third of a
    # flat-gain forward (a 30 MB undo log).
    taken = [workspace.take(name, size, dtype) for name, size, dtype in zip(
        _LENT, (steps, steps, steps, steps, log, rows * targets),
        (np.int64, np_dtype, np.int64, np_dtype, np_dtype, np_dtype), strict=True)]
    miss = taken[5][:rows * targets].reshape(rows, targets)
    with _numbered(layout, np_dtype) as numbering:
        local = numbering.local
        lists, ends, starts, row_targets = _forward_rows_kernel(
            *head, miss, *tail, tuple(taken[:5]), local, numbering.assigned)
        numbering.assigned = int(ends[3])
    moved, moved_rest, nonzero, nonzero_p, log_value = lists
    tape = FusedTape(rest, first, choice, stop_p, moved[:ends[0]], moved_rest[:ends[0]],
                     moved_end, nonzero[:ends[1]], nonzero_p[:ends[1]], nonzero_end,
                     log_value[:ends[2]], starts, miss, local.e_tgt, local.target_of,
                     local.row_end, row_targets, rooms, dvals, partition)
    for name, buffer in zip(_LENT, (*lists, taken[5]), strict=True):
        workspace.keep_until(tape, name, buffer)
    return torch.from_numpy(s), tape


def fused_backward(layout: CoverageLayout, w: torch.Tensor, lam: float, tau: float,
                   hard: bool, tape: FusedTape, grad: torch.Tensor, prefetch: bool = True
                   ) -> torch.Tensor:
    """The gradient with respect to the rows ``w`` (``(R, n)``) given the cotangent
    ``grad`` of their ``s_k`` (the groups, if any, are the tape's; ``prefetch`` as in
    :func:`fused_forward`)."""
    grouped = tape.partition is not None
    partition = tape.partition or _NO_GROUPS
    gw = _backward_rows_kernel(
        layout.e_ptr, tape.local_tgt, tape.target_of, tape.row_end, tape.row_targets,
        layout.t_ptr, layout.t_el, layout.weights, w.detach().contiguous().numpy(),
        2.0 * lam, float(tau), bool(hard), tape.rest, tape.first, tape.choice, tape.moved,
        tape.moved_rest, tape.moved_end, tape.nonzero, tape.nonzero_p, tape.nonzero_end,
        tape.log_value, tape.starts, tape.weighted_miss, grad.detach().contiguous().numpy(),
        grouped, partition.groups, partition.size, tape.rooms, tape.dvals, bool(prefetch))
    return torch.from_numpy(gw)
